"""Segment 0 is the map frame: a map built in a later segment's frame is moved back by the repair of
segment 0's healthy frames."""
import numpy as np
from scipy.spatial.transform import Rotation

from pipelines.map_anchor import first_segment_anchor
from scanmap import geometry


def _poses(rng, m):
    return np.array([geometry.make_T(Rotation.from_rotvec(rng.normal(0, 0.5, 3)).as_matrix(), rng.uniform(-2, 2, 3))
                     for _ in range(m)])


def test_the_repair_of_segment_0s_frame_moves_the_map_into_its_frame():
    seed = int(np.random.default_rng().integers(0, 2 ** 31))
    print("seed", seed)
    rng = np.random.default_rng(seed)
    T_true = _poses(rng, 8)
    B = geometry.make_T(Rotation.from_rotvec(rng.uniform(-0.02, 0.02, 3)).as_matrix(), rng.uniform(-0.03, 0.03, 3))
    segment = np.array([0] + [1] * 7)
    T_final = B @ T_true               # the map in segment 1's frame, frame 0 repaired onto it
    status = ["repaired"] + ["tracker"] * 7
    healthy = np.ones(8, bool)
    A = first_segment_anchor(T_final, T_true, status, segment, healthy, ref=1)
    assert np.allclose(A @ T_final, T_true, atol=1e-9)
    assert first_segment_anchor(T_final, T_true, status, segment, healthy, ref=0) is None
    for other in ("verified", "rejected", "tracker"):
        assert first_segment_anchor(T_final, T_true, [other] + status[1:], segment, healthy, ref=1) is None
    assert first_segment_anchor(T_final, T_true, status, segment, np.r_[False, healthy[1:]], ref=1) is None
    # two healthy frames in segment 0 that were not the map frame disagreed: no anchor from either
    assert first_segment_anchor(T_final, T_true, status[:1] * 2 + status[2:], np.r_[0, 0, segment[2:]], healthy,
                                ref=1) is None
