"""A cross-group pair joins panoramas only if the tracker check could catch it being wrong."""
import numpy as np

from pipelines.stitching.decompose import MotionEstimate
from pipelines.stitching.homography import HomographyResult
from pipelines.stitching.run import PairResult, _cross_group_problem
from scanmap.config import StitchConfig


def _pair(sigma_deg: float | None, ok: bool = True) -> PairResult:
    hom = HomographyResult(np.eye(3) if ok else None, np.ones(20, bool), 20, "" if ok else "too few inliers")
    motion = None
    if sigma_deg is not None:
        motion = MotionEstimate(R=np.eye(3), cov=np.diag([np.radians(sigma_deg) ** 2] * 3 + [1e-6] * 3))
    return PairResult(3, 9, hom, motion)


def test_weakly_constrained_cross_group_pair_is_refused():
    cfg = StitchConfig()
    why = _cross_group_problem(_pair(1.6), cfg)
    assert "rotation uncertain by 1.6 deg" in why and "flag_rotation_deg" in why


def test_well_constrained_or_unmeasured_pair_is_kept():
    cfg = StitchConfig()
    assert _cross_group_problem(_pair(0.3), cfg) == ""
    assert _cross_group_problem(_pair(None), cfg) == ""      # no depth: no sigma, as before


def test_rejected_homography_keeps_its_reason():
    assert _cross_group_problem(_pair(0.3, ok=False), StitchConfig()) == "too few inliers"
