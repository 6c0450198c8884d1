"""Every occupied point held by a box, and the boxes brought within a budget.

cover_rest: the occupied points no box holds (a trimmed fringe, a wall's far percentile) get boxes of
their own, unless they are isolated noise (a connected clump of at most cover_noise_points points).
merge_to_budget: pairs of neighbouring boxes are replaced by the gravity-aligned box around both,
cheapest first (least volume added to their union), until at most max_boxes remain, or until the added volume would
pass max_excess_m3. Candidate pairs are each box's nearest neighbours (a heap with lazy deletion):
time grows with n log n in the boxes, not n^3.
"""
from __future__ import annotations

import heapq

import numpy as np

from scanmap.config import ObstaclesConfig
from scanmap.errors import warn

from .boxes import Box, rect, yaw_of, yaw_pose
from .pieces import cell_keys, label_cells, min_area_yaw, snap_yaw
from .union import hull_fits, merge_costs, third_bound


def points_in_boxes(p_F: np.ndarray, boxes: list[Box], tol: float = 1e-9, cell: float = 0.25):
    """Per box, the indices (k,) of points p_F (n, 3) inside it (grown by tol). Points are bucketed
    once by coarse cells (cell, m); each box tests only the points of the cells its bounds touch."""
    if not len(p_F):
        for _ in boxes:
            yield np.zeros(0, np.int64)
        return
    keys = cell_keys(np.floor(p_F / cell).astype(np.int64))
    order = np.argsort(keys)
    skeys = keys[order]
    for b in boxes:
        c = b.corners()
        lo = np.floor((c.min(axis=0) - tol) / cell).astype(np.int64)
        hi = np.floor((c.max(axis=0) + tol) / cell).astype(np.int64)
        grid = np.stack(np.meshgrid(*[np.arange(a, z + 1) for a, z in zip(lo, hi)], indexing="ij"), -1)
        k = cell_keys(grid.reshape(-1, 3))
        start, end = np.searchsorted(skeys, k, "left"), np.searchsorted(skeys, k, "right")
        nz = end > start
        start, end = start[nz], end[nz]
        lens = end - start
        # the concatenated ranges start..end of every touched cell
        idx = order[np.repeat(start - np.cumsum(np.r_[0, lens[:-1]]), lens) + np.arange(lens.sum())]
        yield idx[b.contains(p_F[idx], tol)]


def covered(p_F: np.ndarray, boxes: list[Box], tol: float = 1e-9) -> np.ndarray:
    """(n,) bool: points p_F (n, 3) inside any box (grown by tol)."""
    out = np.zeros(len(p_F), bool)
    for idx in points_in_boxes(p_F, boxes, tol):
        out[idx] = True
    return out


def cover_rest(p_F: np.ndarray, occ: np.ndarray, boxes: list[Box], cfg: ObstaclesConfig):
    """Boxes (not yet inflated) for the occupied points occ (m,) (indices into p_F) that no box in
    `boxes` (inflated) holds; returns (new boxes, indices called noise)."""
    rest = occ[~covered(p_F[occ], boxes)]
    if not len(rest):
        return [], np.zeros(0, np.int64)
    lab, nlab = label_cells(np.floor(p_F[rest] / cfg.grid).astype(np.int64))
    order = np.argsort(lab, kind="stable")
    bounds = np.searchsorted(lab[order], np.arange(nlab + 1))
    new, noise = [], []
    for c in range(nlab):
        members = rest[order[bounds[c]:bounds[c + 1]]]
        if len(members) <= cfg.cover_noise_points:
            noise.append(members)
            continue
        centre, yaw, size = snap_yaw(p_F[members], rect(p_F[members], min_area_yaw(p_F[members, :2])),
                                     cfg.yaw_snap_gain)
        new.append(Box(yaw_pose(yaw, centre), size, "cover", members))
    return new, np.concatenate(noise) if noise else np.zeros(0, np.int64)


def _merged(a: Box, b: Box, corners: np.ndarray) -> Box:
    """The tightest of the gravity-aligned boxes around a and b (their corners (16, 3)) with a's,
    b's or the floor frame's yaw."""
    fits = [rect(corners, yaw) for yaw in {round(yaw_of(a.T), 6), round(yaw_of(b.T), 6), 0.0}]
    centre, yaw, size = min(fits, key=lambda f: float(np.prod(f[2])))
    return Box(yaw_pose(yaw, centre), size, "yaw", np.concatenate([a.members, b.members]))


def _hull_volumes(corners: np.ndarray, yaws: np.ndarray) -> np.ndarray:
    """(k,) smallest volume of the gravity-aligned boxes around corners (k, m, 3) with the yaws (k, y)."""
    c, s = np.cos(yaws)[:, :, None], np.sin(yaws)[:, :, None]
    x, y = corners[:, None, :, 0], corners[:, None, :, 1]
    u, v = x * c + y * s, -x * s + y * c                                 # (k, y, m)
    h = np.ptp(corners[:, :, 2], axis=1)
    return (np.ptp(u, axis=2) * np.ptp(v, axis=2)).min(axis=1) * h


def _pair_volume_costs(i: int, js: np.ndarray, corners: np.ndarray, vols: np.ndarray, yaws: np.ndarray,
                       upright: np.ndarray) -> np.ndarray:
    """(k,) volume each merge of box i with boxes js (k,) adds to the pair's union (the pool's corners
    (N, 8, 3), volumes, yaws, whether gravity-aligned (N,))."""
    aligned = _aligned(yaws[i], yaws[js], upright[js] & upright[i])
    y = np.c_[np.full(len(js), yaws[i]), yaws[js], np.zeros(len(js))]
    hull = _hull_volumes(np.concatenate([np.broadcast_to(corners[i], (len(js), 8, 3)), corners[js]], axis=1), y)
    return hull - vols[i] - vols[js] + _overlaps(corners[i], yaws[i], corners[js], aligned)


def _aligned(yaw_i: float, yaws: np.ndarray, upright: np.ndarray) -> np.ndarray:
    """(k,) bool: gravity-aligned pairs (upright (k,): both are) whose yaws match modulo 90 deg."""
    d = np.abs((yaws - yaw_i + np.pi / 4) % (np.pi / 2) - np.pi / 4)
    return upright & (d < 1e-6)


def _overlaps(corners_i: np.ndarray, yaw_i: float, corners: np.ndarray, aligned: np.ndarray) -> np.ndarray:
    """(k,) volume box i (corners (8, 3), yaw) shares with each of k boxes (corners (k, 8, 3)): exact for
    the aligned pairs (k,) (_aligned), 0 otherwise (merged, such a pair must pay for the volume it
    adds to their union, not to their sum)."""
    c, s = np.cos(yaw_i), np.sin(yaw_i)
    R = np.array([[c, -s], [s, c]])
    q_i, q = corners_i[:, :2] @ R, corners[:, :, :2] @ R                    # (8, 2), (k, 8, 2)
    lo = np.maximum(q_i.min(axis=0), q.min(axis=1))
    hi = np.minimum(q_i.max(axis=0), q.max(axis=1))
    z = np.minimum(corners_i[:, 2].max(), corners[:, :, 2].max(axis=1)) - \
        np.maximum(corners_i[:, 2].min(), corners[:, :, 2].min(axis=1))
    vol = np.prod(np.clip(hi - lo, 0, None), axis=1) * np.clip(z, 0, None)
    return np.where(aligned, vol, 0.0)


def merge_to_budget(boxes: list[Box], cfg: ObstaclesConfig) -> tuple[list[Box], dict]:
    """Merge cheapest-first until len <= cfg.max_boxes (and pairs that cost no volume at all);
    returns (boxes, stats: boxes before, merges, added volume m3, whether the budget was met)."""
    n0, v0 = len(boxes), float(sum(b.volume for b in boxes))
    pool: list[Box] = list(boxes)
    cap = 2 * len(pool) + 1                 # every merge adds one box: at most n - 1 of them
    centres, alive, upright = np.zeros((cap, 3)), np.zeros(cap, bool), np.zeros(cap, bool)
    vols, yaws, corners = np.zeros(cap), np.zeros(cap), np.zeros((cap, 8, 3))
    Rs, halves, lo, hi = np.zeros((cap, 3, 3)), np.zeros((cap, 3)), np.zeros((cap, 3)), np.zeros((cap, 3))
    live = (alive, Rs, centres, halves, lo, hi)

    def enter(k: int, b: Box) -> None:
        centres[k], alive[k], vols[k], yaws[k], corners[k] = b.T[:3, 3], True, b.volume, yaw_of(b.T), b.corners()
        upright[k] = abs(b.T[2, 2]) > 1 - 1e-9
        Rs[k], halves[k], lo[k], hi[k] = b.T[:3, :3], 0.5 * b.size, corners[k].min(axis=0), corners[k].max(axis=0)

    for k, b in enumerate(pool):
        enter(k, b)
    heap: list[tuple[float, int, int, bool]] = []    # (cost or a lower bound of it, i, j, whether exact)

    def merge(i: int, j: int) -> Box:
        return _merged(pool[i], pool[j], np.vstack([corners[i], corners[j]]))

    def pair_costs(i: int, js: np.ndarray):
        """(k,) cost over the pair's union, the merged boxes, whether that cost is exact (k,)."""
        aligned = _aligned(yaws[i], yaws[js], upright[js] & upright[i])
        y = np.c_[np.full(len(js), yaws[i]), yaws[js], np.zeros(len(js))]
        fit = hull_fits(np.concatenate([np.broadcast_to(corners[i], (len(js), 8, 3)), corners[js]], axis=1), y)
        cost = np.prod(fit[2], axis=1) - vols[i] - vols[js] + _overlaps(corners[i], yaws[i], corners[js], aligned)
        apart = np.any((lo[js] > hi[i]) | (hi[js] < lo[i]), axis=1)
        return cost, fit, aligned | apart

    def push(i: int) -> None:
        d = np.linalg.norm(centres[:len(pool)] - centres[i], axis=1)
        d[~alive[:len(pool)]] = np.inf
        d[i] = np.inf
        js = np.argsort(d)[:cfg.merge_neighbours]
        js = js[np.isfinite(d[js])]
        if not len(js):
            return
        if not cfg.budget_union:
            for j, cost in zip(js, _pair_volume_costs(i, js, corners, vols, yaws, upright)):
                heapq.heappush(heap, (float(cost), i, int(j), True))
            return
        costs, fit, exact = pair_costs(i, js)
        # what third boxes may hold of the merged box: a bound from bounding boxes; the exact cost
        # (union.merge_costs) only for the candidates that come to the top of the heap
        bound = third_bound(i, js, fit, live)
        costs, exact = np.where(bound > 0, np.maximum(costs - bound, 0.0), costs), exact & (bound <= 0)
        for j, cost, ex in zip(js, costs, exact):
            heapq.heappush(heap, (float(cost), i, int(j), bool(ex)))

    def refine(i: int, j: int) -> float:
        js = np.array([j])
        aligned = _aligned(yaws[i], yaws[js], upright[js] & upright[i])
        shared = _overlaps(corners[i], yaws[i], corners[js], aligned)
        return float(merge_costs(i, js, vols, shared, aligned, corners, yaws, live)[0][0])

    for i in range(len(pool)):
        push(i)
    count, added, merges = len(pool), 0.0, 0
    while count > 1:
        if not heap and count > cfg.max_boxes:
            # every candidate of the live boxes went stale: pair them afresh
            for i in np.flatnonzero(alive):
                push(int(i))
        if not heap:
            break
        cost, i, j, exact = heap[0]
        if count <= cfg.max_boxes and cost > 0:
            break
        heapq.heappop(heap)
        if not (alive[i] and alive[j]):
            continue
        if not exact:
            heapq.heappush(heap, (refine(i, j), i, j, True))
            continue
        if cfg.max_excess_m3 > 0 and added + cost > cfg.max_excess_m3 and count > cfg.max_boxes:
            warn(f"{count} boxes: reaching max_boxes = {cfg.max_boxes} would add more than "
                 f"max_excess_m3 = {cfg.max_excess_m3} m3 of empty space")
            break
        m = merge(i, j)
        alive[i] = alive[j] = False
        pool.append(m)
        enter(len(pool) - 1, m)
        added += max(cost, 0.0)
        merges += 1
        count -= 1
        push(len(pool) - 1)
    out = [b for b, a in zip(pool, alive) if a]
    v1 = float(sum(b.volume for b in out))
    return out, {"boxes_before_budget": n0, "merges": merges, "volume_before_budget_m3": v0,
                 "budget_added_m3": v1 - v0,
                 "budget_added_empty_m3": added, "budget_met": len(out) <= cfg.max_boxes}
