"""The map frame by contract: the tracking frame of the first frames (segment 0).

When segment 0 has too few healthy frames to be screened (one frame before the first loss), registration
builds the map in the earliest segment with two (pipelines.registration._reference_segment), and every
pose then carries that segment's switching bias (seed 9279: a 15.5 mm bias on all 79 frames, the one
frame before the loss, 2 mm off at its tracker pose, repaired onto it). Where segment 0's healthy
frames were repaired (ICP clearly more consistent and constrained in every direction), their repair is
that bias seen from the map frame: moving every pose by its inverse gives back segment 0's frame.
"""
from __future__ import annotations

import numpy as np

from scanmap import geometry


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
