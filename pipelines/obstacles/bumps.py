"""Low obstacles on the floor (cables, a mat's edge, a rail): what rises out of the floor's own noise
inside its clearance, where the floor plane's band would take it for floor.

A height map of the floor's points (mean height per grid cell, above the fitted plane) is compared
with its local background (a median over [obstacles] floor_bump_window: robust to a ridge narrower
than half of it, and it follows a floor that is not quite flat). A cell is raised where it stands
above its background by floor_bump_sigma times the local noise (1.4826 x the median absolute
residual over twice the window: a smoothed cable fills less than half of it) and by at least
floor_bump_min_m (the map's height resolution). Depth noise raises cells one by one; an obstacle
raises a connected run of them: only runs of at least floor_bump_min_cells cells are kept, and
their points that stand out of the background (by half the threshold) become obstacle points.
A run is grown through the cells above half the threshold from a cell above the full one
(hysteresis): the fused map flattens a cable thinner than its voxel to a ridge of a few mm that
clears the full threshold only here and there along its length.
"""
from __future__ import annotations

import numpy as np

from scanmap.config import ObstaclesConfig

_MAX_CELLS = 1 << 24       # the height map's cells at most (coarser cells above)


def _height_map(q: np.ndarray, cell: float):
    """Mean height per cell of the points q (n, 3) (floor frame): (cell index (n, 2), mean (a, b),
    whether a cell holds points (a, b))."""
    ij = np.floor(q[:, :2] / cell).astype(np.int64)
    ij -= ij.min(axis=0)
    shape = tuple(ij.max(axis=0) + 1)
    flat = np.ravel_multi_index((ij[:, 0], ij[:, 1]), shape)
    cnt = np.bincount(flat, minlength=shape[0] * shape[1]).reshape(shape)
    h = np.bincount(flat, q[:, 2], minlength=cnt.size).reshape(shape) / np.maximum(cnt, 1)
    return ij, h, cnt > 0


def _footprint(p: np.ndarray, origin: np.ndarray, cell: float, shape) -> np.ndarray:
    """(a, b) bool: the height map's cells (origin (2,) cell index, cell m) holding one of the
    points p (m, 3) or next to one."""
    from scipy import ndimage

    out = np.zeros(shape, bool)
    ij = np.floor(p[:, :2] / cell).astype(np.int64) - origin
    ij = ij[np.all((ij >= 0) & (ij < shape), axis=1)]
    out[ij[:, 0], ij[:, 1]] = True
    return ndimage.binary_dilation(out, np.ones((3, 3), bool))


def _runs(strong: np.ndarray, weak: np.ndarray, min_cells: int) -> np.ndarray:
    """(a, b) bool: the connected runs (8-neighbours) of weak cells (a, b) that hold a strong cell
    (a subset of weak) and at least min_cells cells (hysteresis, as Canny's edges). A cable the map
    flattened to a few millimetres rises above the full threshold only here and there along its
    length; noise at half the threshold does not join into long runs, and a run needs one cell
    above the full threshold."""
    from scipy import ndimage

    lab, n = ndimage.label(weak, structure=np.ones((3, 3)))
    if not n:
        return np.zeros(weak.shape, bool)
    sizes = np.bincount(lab.ravel(), minlength=n + 1)
    seeded = np.bincount(lab[strong], minlength=n + 1) > 0
    ok = (sizes >= min_cells) & seeded
    ok[0] = False
    return ok[lab]


def floor_bumps(p_F: np.ndarray, floor: np.ndarray, bases: np.ndarray, cfg: ObstaclesConfig) -> np.ndarray:
    """(k,) indices of the floor points floor (k0,) (into p_F (n, 3), floor frame) that belong to a
    low obstacle on the floor. bases (b,): the points just above the clearance (what stands on the
    floor): cells next to them are left out, their boxes reach down to the floor anyway, and their
    feet's few millimetres are where two sessions' maps would call a cell raised or not."""
    from scipy import ndimage

    if cfg.floor_bump_sigma <= 0 or len(floor) < 100:
        return np.zeros(0, np.int64)
    q = p_F[floor]
    cell = cfg.grid
    while np.prod(np.ptp(q[:, :2], axis=0) / cell + 1) > _MAX_CELLS:
        cell *= 2
    ij, h, has = _height_map(q, cell)
    origin = np.floor(q[:, :2] / cell).astype(np.int64).min(axis=0)
    # empty cells (under an obstacle, unseen) take their nearest seen cell's height
    near = ndimage.distance_transform_edt(~has, return_distances=False, return_indices=True)
    h = h[near[0], near[1]]
    w = max(3, int(round(cfg.floor_bump_window / cell)) | 1)
    resid = h - ndimage.median_filter(h, size=w, mode="nearest")
    # the noise over twice the window, on every other cell (it varies slowly; a sixteenth of the work)
    half = ndimage.median_filter(np.abs(resid[::2, ::2]), size=w, mode="nearest")
    sigma = 1.4826 * np.repeat(np.repeat(half, 2, axis=0), 2, axis=1)[:h.shape[0], :h.shape[1]]
    thr = np.maximum(cfg.floor_bump_sigma * sigma, cfg.floor_bump_min_m)
    free = has & ~_footprint(p_F[bases], origin, cell, h.shape)
    run = _runs(free & (resid > thr), free & (resid > 0.5 * thr), cfg.floor_bump_min_cells)
    if not run.any():
        return np.zeros(0, np.int64)
    # a point joins its cell's run where it stands out of the background by half the threshold
    # (the floor's own points in the cell stay floor), above the plane (boxes stand on it)
    i, j = ij[:, 0], ij[:, 1]
    return floor[run[i, j] & (q[:, 2] > h[i, j] - resid[i, j] + 0.5 * thr[i, j]) & (q[:, 2] > 0)]
