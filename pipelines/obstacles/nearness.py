"""Which empty space lies close to an occupied surface: there a box's extra volume costs a planner
little (the margin it pads obstacles with already takes it), farther out it blocks free space.

The budget weighs the empty space its merges add by this: far space counts in full, space within
[obstacles] budget_near_m of an occupied point by budget_near_weight. So merges spend the budget on
the space that hugs the obstacles (the gaps between a shelf's boards, a chair's seat and its back)
before the open space between obstacles.
"""
from __future__ import annotations

import numpy as np

_MAX_CELLS = 1 << 26       # the dense bitmap's cells at most (64 MB); coarser cells above


class NearCells:
    """A bitmap over the floor frame: cells within `radius` (m) of a cell holding one of points
    (n, 3), on cells of `cell` m (coarser where the points' bounds would need more than _MAX_CELLS)."""

    def __init__(self, points: np.ndarray, cell: float, radius: float):
        points = np.asarray(points, float).reshape(-1, 3)
        lo, hi = points.min(axis=0) - radius, points.max(axis=0) + radius
        while np.prod(np.ceil((hi - lo) / cell) + 3) > _MAX_CELLS:
            cell *= 2
        self.cell, self.lo = cell, lo - cell
        shape = (np.ceil((hi - lo) / cell) + 3).astype(np.int64)
        self.shape = shape
        self.bits = np.zeros(int(np.prod(shape)), bool)
        ijk = np.floor((points - self.lo) / cell).astype(np.int64)
        occ = np.unique(np.ravel_multi_index(ijk.T, shape))
        r = int(np.floor(radius / cell))
        grid = np.arange(-r, r + 1)
        offsets = np.stack(np.meshgrid(grid, grid, grid, indexing="ij"), -1).reshape(-1, 3)
        # a cell is near when its centre lies within radius of an occupied cell's centre (the
        # bitmap's border of 1 + r cells keeps every offset inside: flat offsets do not wrap)
        offsets = offsets[np.einsum("ij,ij->i", offsets, offsets) * cell ** 2 <= radius ** 2 + 1e-12]
        for o in offsets @ np.array([shape[1] * shape[2], shape[2], 1]):
            self.bits[occ + o] = True

    def near(self, p: np.ndarray) -> np.ndarray:
        """(...) bool for points p (..., 3): near an occupied point (outside the bitmap: far)."""
        ijk = np.floor((p - self.lo) / self.cell).astype(np.int64)
        ok = np.all((ijk >= 0) & (ijk < self.shape), axis=-1)
        flat = np.ravel_multi_index(np.moveaxis(np.where(ok[..., None], ijk, 0), -1, 0), self.shape)
        return ok & self.bits[flat]


def weights(near: NearCells | None, points: np.ndarray, near_weight: float) -> np.ndarray:
    """(...) what a unit of empty volume at points (..., 3) costs: 1 far from the occupied points,
    near_weight close to them (1 everywhere without `near`)."""
    if near is None:
        return np.ones(points.shape[:-1])
    return np.where(near.near(points), near_weight, 1.0)
