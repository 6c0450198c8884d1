"""Boxes joined: thin pieces bridged up to what stands on them, stacked pieces of one object merged."""
from __future__ import annotations

import numpy as np

from scanmap.config import ObstaclesConfig

from .boxes import GRAVITY_ALIGNED, Box, hull_box, yaw_of


def bridge_gaps(boxes: list[Box], cfg: ObstaclesConfig) -> None:
    """Close vertical gaps above thin pieces (in place, floor frame, before the margin).

    A thin table leg is nearly all depth edge: the map holds it in pieces, and the stretches between
    them (and up to the table top) belong to the leg too. A thin piece (both horizontal sides <=
    bridge_max_width) is extended up to the bottom of the nearest box above it, at most bridge_max_gap
    away, that stands over it (either box's centre inside the other's footprint)."""
    for i, b in enumerate(boxes):
        if b.kind not in ("yaw", "small") or max(b.size[0], b.size[1]) > cfg.bridge_max_width:
            continue
        lo, top = b.z_range
        best = None
        for j, b2 in enumerate(boxes):
            if j == i or b2.kind in ("oriented", "wall"):
                continue
            gap = b2.z_range[0] - top
            if not (0 < gap <= cfg.bridge_max_gap) or (best is not None and gap >= best):
                continue
            if b2.footprint_holds(b.T[:2, 3], cfg.grid) or b.footprint_holds(b2.T[:2, 3], cfg.grid):
                best = gap
        if best is not None:
            b.set_z_range(lo, top + best)


def _stack_merge(a: Box, b: Box, cfg: ObstaclesConfig) -> tuple[float, Box] | None:
    """(volume ratio, merged box) of two stacked gravity-aligned boxes of one object, or None."""
    if a.kind not in ("yaw", "small") or b.kind not in ("yaw", "small"):
        return None
    (a0, a1), (b0, b1) = a.z_range, b.z_range
    if a0 > b1 + cfg.grid or b0 > a1 + cfg.grid:
        return None
    if not (a.footprint_holds(b.T[:2, 3], 0.0) or b.footprint_holds(a.T[:2, 3], 0.0)):
        return None
    dy = abs(np.degrees(yaw_of(a.T)) % 90 - np.degrees(yaw_of(b.T)) % 90)
    if min(dy, 90 - dy) > cfg.merge_max_yaw_deg:
        return None
    big = a if a.volume >= b.volume else b
    m = hull_box(a, b, yaw_of(big.T))
    ratio = np.prod(m.size + cfg.grid) / (np.prod(a.size + cfg.grid) + np.prod(b.size + cfg.grid))
    return (float(ratio), m) if ratio <= 1 + cfg.merge_gain else None


def merge_stacked(boxes: list[Box], cfg: ObstaclesConfig) -> list[Box]:
    """Merge gravity-aligned boxes stacked on one another into one where the box around both is hardly
    larger than the two (<= 1 + merge_gain times their volumes).

    A face's base seen through multipath recedes a few centimetres, and a cut there leaves the lower
    box narrower than the object; a leg held in pieces by the map is one leg. A table top over its legs
    is not merged: the box around both is many times their volume. Greedy, best pair first.
    """
    boxes = list(boxes)
    while True:
        best = None
        for i in range(len(boxes)):
            for j in range(i + 1, len(boxes)):
                m = _stack_merge(boxes[i], boxes[j], cfg)
                if m is not None and (best is None or m[0] < best[0]):
                    best = (m[0], i, j, m[1])
        if best is None:
            return boxes
        _, i, j, m = best
        boxes = [b for k, b in enumerate(boxes) if k not in (i, j)] + [m]
