"""The map frame by contract: the tracking frame of the first frames (segment 0).

When segment 0 has too few healthy frames to be screened (one frame before the first loss), registration
builds the map in the earliest segment with two (pipelines.registration._reference_segment), and every
pose then carries that segment's switching bias (seed 9279: a 15.5 mm bias on all 79 frames, the one
frame before the loss, 2 mm off at its tracker pose, repaired onto it). Where segment 0's healthy
frames were repaired (ICP clearly more consistent and constrained in every direction), their repair is
that bias seen from the map frame: moving every pose by its inverse gives back segment 0's frame.

Where that frame's ICP clearly cuts its misfit but leaves a direction held too weakly for a repair
(weak_anchor), the map is still moved, along the directions its information holds above the floor of
a free one: a repair that is wrong leaves the frame out, but the map must be in some frame, and the
alternative, the next segment's, carries the whole switching bias (3-30 mm) on every pose. Seed 47190:
the frame's ICP 4.7 mm from its true pose in the map, sigma 3.4 mm in its weakest direction, the
bias 26.5 mm on all 77 frames used.
"""
from __future__ import annotations

import numpy as np

from scanmap import geometry

from .segment_partial import constrained_correction, from_twist, twist


def first_segment_anchor(T_final: np.ndarray, T_prior: np.ndarray, status: list[str], segment: np.ndarray,
                         healthy: np.ndarray, ref: int) -> np.ndarray | None:
    """The world transform A (4, 4) taking the poses T_final (m, 4, 4) built in segment `ref`'s tracking
    frame into segment 0's: A T_final[k] = T_prior[k] for the healthy frame k of segment 0 (mask
    healthy (m,), labels segment (m,)) whose status is "repaired". Only where segment 0 has a single
    healthy frame (too few to be screened, so skipped as the map frame); None when ref is 0, when it
    has several (they disagreed with each other), or when that frame was not repaired (verified: no
    bias between the two; rejected: nothing to anchor to)."""
    first = np.flatnonzero(healthy & (segment == 0))
    # two or more healthy frames and still not the map frame: they disagree with each other
    # (_map_frame), and a repair of one of them is no measure of the bias
    if ref == 0 or len(first) != 1:
        return None
    k = int(first[0])
    return T_prior[k] @ geometry.invert(T_final[k]) if status[k] == "repaired" else None


def weak_anchor(T_icp: np.ndarray, T_prior: np.ndarray, H: np.ndarray, count: int, length: float,
                pivot: np.ndarray, floor: float) -> tuple[np.ndarray | None, dict]:
    """The world transform A (4, 4) taking the map into segment 0's tracking frame from its single
    healthy frame's ICP pose T_icp (4, 4) in the map, whose tracker pose T_prior (4, 4) is in segment
    0's frame: ICP's move from T_prior is kept along the scaled eigen-directions of its information H
    (6, 6) about `pivot` (3,) (from `count` correspondences, rotation scaled by `length` m) whose
    per-point eigenvalue is at least `floor`, dropped along the free ones, and A undoes what is kept.
    None when no direction reaches the floor; the figures (directions kept, constraint, the move
    dropped in mm) in the dict."""
    x = twist(T_icp @ geometry.invert(T_prior), pivot)
    p = constrained_correction([H], [x], [count], length, floor, 0.0, np.inf, np.inf, 1)
    info = {"anchor_directions": p["strong"], "anchor_constraint": p["constraint"],
            "anchor_dropped_mm": p["weak_move_mm"]}
    return (None if p["x"] is None else geometry.invert(from_twist(p["x"], pivot))), info
