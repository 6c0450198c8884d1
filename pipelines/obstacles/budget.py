"""Every occupied point held by a box, and the boxes brought within a budget.

cover_rest: the occupied points no box holds (a trimmed fringe, a wall's far percentile) get boxes of
their own, unless they are isolated noise (a connected clump of at most cover_noise_points points).
merge_to_budget: pairs of neighbouring boxes are replaced by the gravity-aligned box around both,
cheapest first (least added volume), until at most max_boxes remain, or until the added volume would
pass max_excess_m3. Candidate pairs are each box's nearest neighbours (a heap with lazy deletion):
time grows with n log n in the boxes, not n^3.
"""
from __future__ import annotations

import heapq

import numpy as np

from scanmap.config import ObstaclesConfig
from scanmap.errors import warn

from .boxes import Box, hull_box, rect, yaw_of, yaw_pose
from .pieces import label_cells, min_area_yaw


def covered(p_F: np.ndarray, boxes: list[Box], tol: float = 1e-9) -> np.ndarray:
    """(n,) bool: points p_F (n, 3) inside any box (grown by tol). Each box tests only the points in
    its axis-aligned bounds (points sorted by x once)."""
    out = np.zeros(len(p_F), bool)
    if not len(p_F):
        return out
    order = np.argsort(p_F[:, 0])
    xs = p_F[order, 0]
    for b in boxes:
        c = b.corners()
        lo, hi = c.min(axis=0) - tol, c.max(axis=0) + tol
        i0, i1 = np.searchsorted(xs, [lo[0], hi[0]])
        idx = order[i0:i1]
        q = p_F[idx]
        idx = idx[np.all((q[:, 1:] >= lo[1:]) & (q[:, 1:] <= hi[1:]), axis=1)]
        out[idx[b.contains(p_F[idx], tol)]] = True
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
        centre, yaw, size = rect(p_F[members], min_area_yaw(p_F[members, :2]))
        new.append(Box(yaw_pose(yaw, centre), size, "cover", members))
    return new, np.concatenate(noise) if noise else np.zeros(0, np.int64)


def _merged(a: Box, b: Box) -> Box:
    """The tightest of the gravity-aligned boxes around a and b with a's, b's or the floor frame's yaw."""
    cands = [hull_box(a, b, yaw, "yaw") for yaw in {round(yaw_of(a.T), 6), round(yaw_of(b.T), 6), 0.0}]
    return min(cands, key=lambda m: m.volume)


def _neighbours(centres: np.ndarray, i: int, alive: np.ndarray, k: int) -> np.ndarray:
    d = np.linalg.norm(centres - centres[i], axis=1)
    d[~alive] = np.inf
    d[i] = np.inf
    j = np.argsort(d)[:k]
    return j[np.isfinite(d[j])]


def merge_to_budget(boxes: list[Box], cfg: ObstaclesConfig) -> tuple[list[Box], dict]:
    """Merge cheapest-first until len <= cfg.max_boxes (and pairs that cost no volume at all);
    returns (boxes, stats: boxes before, merges, added volume m3, whether the budget was met)."""
    n0, v0 = len(boxes), float(sum(b.volume for b in boxes))
    pool: list[Box | None] = list(boxes)
    centres = [b.T[:3, 3] for b in boxes]
    alive = [True] * len(pool)
    heap: list[tuple[float, int, int]] = []

    def push(i: int) -> None:
        C, A = np.array(centres), np.array(alive)
        for j in _neighbours(C, i, A, cfg.merge_neighbours):
            m = _merged(pool[i], pool[int(j)])
            heapq.heappush(heap, (m.volume - pool[i].volume - pool[int(j)].volume, i, int(j)))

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
        cost, i, j = heap[0]
        if count <= cfg.max_boxes and cost > 0:
            break
        heapq.heappop(heap)
        if not (alive[i] and alive[j]):
            continue
        if cfg.max_excess_m3 > 0 and added + cost > cfg.max_excess_m3 and count > cfg.max_boxes:
            warn(f"{count} boxes: reaching max_boxes = {cfg.max_boxes} would add more than "
                 f"max_excess_m3 = {cfg.max_excess_m3} m3 of empty space")
            break
        m = _merged(pool[i], pool[j])
        alive[i] = alive[j] = False
        pool.append(m)
        centres.append(m.T[:3, 3])
        alive.append(True)
        added += max(cost, 0.0)
        merges += 1
        count -= 1
        push(len(pool) - 1)
    out = [b for b, a in zip(pool, alive) if a]
    v1 = float(sum(b.volume for b in out))
    return out, {"boxes_before_budget": n0, "merges": merges, "volume_before_budget_m3": v0,
                 "budget_added_m3": v1 - v0, "budget_met": len(out) <= cfg.max_boxes}
