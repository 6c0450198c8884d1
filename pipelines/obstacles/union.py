"""What a merge costs the box set: the empty space it adds to the union of all the boxes, not its
volume over the two boxes' volumes.

Every occupied cell lies in a box (cover_rest), so a cell of the merged box is new empty space only
where no live box holds it yet. The pair's own shared volume is exact for gravity-aligned boxes of
matching yaw (mod 90 deg); the rest (the overlap of boxes at other yaws, what third boxes already
hold) is counted on a fixed lattice of points in the merged box (the share of its points outside the
pair that another box holds scales the pair's exact cost): deterministic, and a few hundred
containment tests per candidate, not a pass over an occupancy grid.
"""
from __future__ import annotations

import numpy as np

LATTICE = (8, 8, 4)     # points along the merged box's x, y, z


def hull_fits(corners: np.ndarray, yaws: np.ndarray):
    """The smallest gravity-aligned box around corners (k, m, 3) over the candidate yaws (k, y):
    (yaw (k,), centre (k, 3), size (k, 3))."""
    c, s = np.cos(yaws)[:, :, None], np.sin(yaws)[:, :, None]
    x, y = corners[:, None, :, 0], corners[:, None, :, 1]
    u, v = x * c + y * s, -x * s + y * c                                 # (k, y, m)
    best = np.argmin(np.ptp(u, axis=2) * np.ptp(v, axis=2), axis=1)
    r = np.arange(len(corners))
    u, v, z = u[r, best], v[r, best], corners[:, :, 2]
    lo = np.stack([u.min(axis=1), v.min(axis=1), z.min(axis=1)], axis=1)
    hi = np.stack([u.max(axis=1), v.max(axis=1), z.max(axis=1)], axis=1)
    yaw = yaws[r, best]
    mu, mv = 0.5 * (lo[:, 0] + hi[:, 0]), 0.5 * (lo[:, 1] + hi[:, 1])
    centre = np.stack([np.cos(yaw) * mu - np.sin(yaw) * mv, np.sin(yaw) * mu + np.cos(yaw) * mv,
                       0.5 * (lo[:, 2] + hi[:, 2])], axis=1)
    return yaw, centre, hi - lo


def lattice(yaw: np.ndarray, centre: np.ndarray, size: np.ndarray, shape: tuple = LATTICE) -> np.ndarray:
    """(k, s, 3) points at the centres of a fixed split of each gravity-aligned box (yaw (k,), centre
    (k, 3), size (k, 3)) into shape (3,) cells."""
    axes = [(np.arange(n) + 0.5) / n - 0.5 for n in shape]
    unit = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)     # (s, 3)
    local = unit[None, :, :] * size[:, None, :]
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    return np.stack([c * local[..., 0] - s * local[..., 1], s * local[..., 0] + c * local[..., 1],
                     local[..., 2]], axis=-1) + centre[:, None, :]


def inside(points: np.ndarray, R: np.ndarray, centre: np.ndarray, half: np.ndarray) -> np.ndarray:
    """(k, s) bool: points (k, s, 3) inside box k (rotation R (k, 3, 3), centre (k, 3), half sizes (k, 3))."""
    q = np.matmul(points - centre[:, None, :], R)
    return np.all(np.abs(q) <= half[:, None, :] + 1e-9, axis=2)


def held_elsewhere(points: np.ndarray, lo: np.ndarray, hi: np.ndarray, pair: np.ndarray, boxes,
                   mask: np.ndarray) -> np.ndarray:
    """(k, s) bool: lattice points (k, s, 3) of k merged boxes (bounds lo, hi (k, 3)) inside a live box
    other than the candidate's pair (pair (k, 2) indices); only the points of mask (k, s) are tested
    (False elsewhere). boxes: (alive (N,), R (N, 3, 3), centre (N, 3), half (N, 3), bounds lo (N, 3),
    hi (N, 3)) of the pool."""
    alive, R, centre, half, blo, bhi = boxes
    live = np.flatnonzero(alive)
    near = np.all((blo[live][None] <= hi[:, None]) & (bhi[live][None] >= lo[:, None]), axis=2)      # (k, live)
    near &= (live[None, :] != pair[:, :1]) & (live[None, :] != pair[:, 1:])
    out = np.zeros(points.shape[:2], bool)
    cand, box = np.nonzero(near)
    box = live[box]
    if not len(cand):
        return out
    # every (tested point, near box) of a candidate, flat: kk, ss index the points, grouped by candidate
    kk, ss = np.nonzero(mask)
    counts = np.bincount(kk, minlength=len(points))
    start = np.cumsum(counts) - counts                  # candidate c's points: kk, ss[start[c]:][:counts[c]]
    reps = counts[cand]
    first = np.cumsum(reps) - reps                      # the first combination of each near pair
    pr = np.repeat(np.arange(len(cand)), reps)          # combination -> near pair
    pt = start[cand][pr] + np.arange(len(pr)) - first[pr]
    b = box[pr]
    q = np.matmul((points[kk[pt], ss[pt]] - centre[b])[:, None, :], R[b])[:, 0]
    hit = pt[np.all(np.abs(q) <= half[b] + 1e-9, axis=1)]
    out[kk[hit], ss[hit]] = True
    return out


def _reach(yaw: np.ndarray, size: np.ndarray) -> np.ndarray:
    """(k, 3) half extents of the bounding boxes of gravity-aligned boxes (yaw (k,), size (k, 3))."""
    c, s = np.abs(np.cos(yaw)), np.abs(np.sin(yaw))
    return 0.5 * np.stack([c * size[:, 0] + s * size[:, 1], s * size[:, 0] + c * size[:, 1], size[:, 2]], axis=1)


def third_bound(I: np.ndarray, J: np.ndarray, fit, boxes) -> np.ndarray:
    """(k,) an upper bound of what live boxes other than I (k,) and J (k,) hold of the merged boxes
    fit = (yaw, centre, size) (k,): the summed overlaps of their bounding boxes."""
    alive, _, _, _, blo, bhi = boxes
    yaw, centre, size = fit
    r = _reach(yaw, size)
    lo, hi = centre - r, centre + r
    live = np.flatnonzero(alive)
    ov = np.prod(np.clip(np.minimum(bhi[live][None], hi[:, None]) - np.maximum(blo[live][None], lo[:, None]), 0, None), axis=2)
    ov[(live[None, :] == I[:, None]) | (live[None, :] == J[:, None])] = 0.0
    return ov.sum(axis=1)


def merge_costs(I: np.ndarray, J: np.ndarray, vols: np.ndarray, shared: np.ndarray, upright_shared: np.ndarray,
                corners: np.ndarray, yaws: np.ndarray, boxes, weigh=None):
    """Empty volume (k,) each merge of box I[t] with J[t] (k,) adds to the union of the live boxes,
    with the merged boxes (yaw (k,), centre (k, 3), size (k, 3)). shared (k,): the pair's exact shared
    volume where upright_shared (k,) (gravity-aligned, matching yaw), else it is counted on the lattice.
    corners (N, 8, 3), yaws (N,), vols (N,): the pool's; boxes: as held_elsewhere. weigh: points
    (k, s, 3) -> (k, s) what a unit of empty volume there costs (nearness.weights; None: 1)."""
    k = len(J)
    y = np.c_[yaws[I], yaws[J], np.zeros(k)]
    yaw, centre, size = hull_fits(np.concatenate([corners[I], corners[J]], axis=1), y)
    hull = np.prod(size, axis=1)
    pts = lattice(yaw, centre, size)
    _, R, c, half, _, _ = boxes
    in_i = inside(pts, R[I], c[I], half[I])
    in_j = inside(pts, R[J], c[J], half[J])
    reach = _reach(yaw, size)
    out = ~in_i & ~in_j
    third = held_elsewhere(pts, centre - reach, centre + reach, np.c_[I, J], boxes, out)
    shared = np.where(upright_shared, shared, hull * np.mean(in_i & in_j, axis=1))
    # the share of the merged box outside the pair that no third box holds, from the lattice points
    # there (each weighed by what empty space costs where it lies)
    new = (out & ~third).astype(float)
    if weigh is not None:
        new *= weigh(pts)
    n_out = np.sum(out, axis=1)
    share = np.where(n_out > 0, np.sum(new, axis=1) / np.maximum(n_out, 1), 1.0)
    cost = np.maximum(hull - vols[I] - vols[J] + shared, 0.0) * share
    return cost, (yaw, centre, size)


_LATTICE_CHUNK = 1 << 20     # union_volume's cells per batch


def union_volume(boxes, cell: float) -> float:
    """Volume (m3) of the union of boxes (.corners(), .contains()), counted on a fixed lattice of cell
    centres (cell, m): deterministic, and a box overlap counts once (a sum of volumes counts it
    twice: the union-aware budget's merges overlap by design)."""
    keys = []
    for b in boxes:
        c = b.corners()
        lo = np.floor(c.min(axis=0) / cell).astype(np.int64)
        hi = np.ceil(c.max(axis=0) / cell).astype(np.int64)
        layer = max(1, int(hi[0] - lo[0]) * int(hi[1] - lo[1]))
        step = max(1, _LATTICE_CHUNK // layer)            # z layers at a time: bounded memory
        for z0 in range(int(lo[2]), int(hi[2]), step):
            ijk = np.stack(np.meshgrid(np.arange(lo[0], hi[0]), np.arange(lo[1], hi[1]),
                                       np.arange(z0, min(z0 + step, hi[2])), indexing="ij"), -1).reshape(-1, 3)
            ijk = ijk[b.contains((ijk + 0.5) * cell)]
            keys.append(((ijk[:, 0] + (1 << 20)) << 42) | ((ijk[:, 1] + (1 << 20)) << 21) | (ijk[:, 2] + (1 << 20)))
    return float(len(np.unique(np.concatenate(keys)))) * cell ** 3 if keys else 0.0
