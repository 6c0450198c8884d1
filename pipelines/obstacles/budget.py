"""Every occupied point held by a box, and the boxes brought within a budget.

cover_rest: the occupied points no box holds (a trimmed fringe, a wall's far percentile) get boxes of
their own, unless they are isolated noise (a connected clump of at most cover_noise_points points).
merge_to_budget: pairs of neighbouring boxes are replaced by the gravity-aligned box around both,
cheapest first, until at most max_boxes remain, or until the added volume would pass max_excess_m3.
A merge costs the volume it adds to the pair's union; from 2 x max_boxes boxes on ([obstacles]
budget_union), the empty space it adds to the union of all live boxes (union.py: what third boxes
hold is free). Empty space near occupied points weighs budget_near_weight of the space farther out
(nearness.py; max_excess_m3 counts the weighed volume). Candidate pairs are each box's nearest
neighbours (a heap with lazy deletion; the union costs' exact values computed in batches as their
lower bounds reach the top): time grows with n log n in the boxes, not n^3.
"""
from __future__ import annotations

import heapq

import numpy as np

from scanmap.config import ObstaclesConfig
from scanmap.errors import warn

from .boxes import Box, rect, yaw_of, yaw_pose
from .pieces import cell_keys, label_cells, min_area_yaw, snap_yaw
from .nearness import NearCells, weights
from .regroup import regroup
from .union import LATTICE, hull_fits, inside, lattice, merge_costs, third_bound, union_volume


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


def _aligned(yaw_i: np.ndarray, yaws: np.ndarray, upright: np.ndarray) -> np.ndarray:
    """(k,) bool: gravity-aligned pairs (upright (k,): both are) whose yaws (k,) and (k,) match modulo 90 deg."""
    d = np.abs((yaws - yaw_i + np.pi / 4) % (np.pi / 2) - np.pi / 4)
    return upright & (d < 1e-6)


def _overlaps(corners_i: np.ndarray, yaw_i: np.ndarray, corners: np.ndarray, aligned: np.ndarray) -> np.ndarray:
    """(k,) volume each of k boxes (corners (k, 8, 3), yaws (k,)) shares with its partner (corners
    (k, 8, 3)): exact for the aligned pairs (k,) (_aligned), 0 otherwise (merged, such a pair must
    pay for the volume it adds to their union, not to their sum)."""
    c, s = np.cos(yaw_i), np.sin(yaw_i)
    R = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)                  # (k, 2, 2)
    q_i = np.einsum("kmj,kji->kmi", corners_i[:, :, :2], R)
    q = np.einsum("kmj,kji->kmi", corners[:, :, :2], R)
    lo = np.maximum(q_i.min(axis=1), q.min(axis=1))
    hi = np.minimum(q_i.max(axis=1), q.max(axis=1))
    z = np.minimum(corners_i[:, :, 2].max(axis=1), corners[:, :, 2].max(axis=1)) - \
        np.maximum(corners_i[:, :, 2].min(axis=1), corners[:, :, 2].min(axis=1))
    vol = np.prod(np.clip(hi - lo, 0, None), axis=1) * np.clip(z, 0, None)
    return np.where(aligned, vol, 0.0)


# costs below this (m3) are all alike to the budget's ranking; the tie-break direction (unit)
_COST_FLOOR, _TIE_DIR = 1e-5, np.array([0.8017, 0.5345, 0.2673])


def merge_keys(cost: np.ndarray, mid: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Heap keys (rank (k,), tie-break (k,)) of merges of cost (k,) (m3) between boxes whose centres'
    midpoints are mid (k, 3). step > 0: costs within a factor 1 + step rank alike, and a geometric
    tie-break orders them, so that a second session's slightly other costs (a millimetre more or
    less on a face) keep the merges' order (a different first merge reorders all later ones);
    free merges (cost <= 0) rank first. step = 0: the cost itself."""
    if step <= 0:
        return cost, np.zeros(len(cost))
    rank = np.floor(np.log1p(np.maximum(cost, 0.0) / _COST_FLOOR) / np.log1p(step))
    return np.where(cost <= 0, -1.0, rank), mid @ _TIE_DIR


class _Pool:
    """The boxes of a budget run, live and merged (index = pool index), and their arrays."""

    def __init__(self, boxes: list[Box], near: NearCells | None = None, near_weight: float = 1.0):
        self.boxes = list(boxes)
        self.groups = [np.array([k]) for k in range(len(self.boxes))]      # the boxes each pool box holds
        self.weigh = None if near is None else (lambda pts: weights(near, pts, near_weight))
        cap = 2 * len(self.boxes) + 1            # every merge adds one box: at most n - 1 of them
        self.centres, self.alive, self.upright = np.zeros((cap, 3)), np.zeros(cap, bool), np.zeros(cap, bool)
        self.vols, self.yaws, self.corners = np.zeros(cap), np.zeros(cap), np.zeros((cap, 8, 3))
        self.Rs, self.halves, self.lo, self.hi = np.zeros((cap, 3, 3)), np.zeros((cap, 3)), np.zeros((cap, 3)), np.zeros((cap, 3))
        for k, b in enumerate(self.boxes):
            self._enter(k, b)

    @property
    def live(self):
        """(alive, R, centre, half, lo, hi) as union.held_elsewhere reads them."""
        return self.alive, self.Rs, self.centres, self.halves, self.lo, self.hi

    def _enter(self, k: int, b: Box) -> None:
        c = b.corners()
        self.centres[k], self.alive[k], self.vols[k], self.yaws[k], self.corners[k] = b.T[:3, 3], True, b.volume, yaw_of(b.T), c
        self.upright[k] = abs(b.T[2, 2]) > 1 - 1e-9
        self.Rs[k], self.halves[k], self.lo[k], self.hi[k] = b.T[:3, :3], 0.5 * b.size, c.min(axis=0), c.max(axis=0)

    def merge(self, i: int, j: int) -> int:
        """Replace boxes i and j by the box around both; its pool index."""
        m = _merged(self.boxes[i], self.boxes[j], np.vstack([self.corners[i], self.corners[j]]))
        self.alive[i] = self.alive[j] = False
        self.boxes.append(m)
        self.groups.append(np.concatenate([self.groups[i], self.groups[j]]))
        self._enter(len(self.boxes) - 1, m)
        return len(self.boxes) - 1

    def neighbours(self, i: int, k: int) -> np.ndarray:
        """The (at most) k live boxes nearest to box i, by centre."""
        n = len(self.boxes)
        d = np.linalg.norm(self.centres[:n] - self.centres[i], axis=1)
        d[~self.alive[:n]] = np.inf
        d[i] = np.inf
        js = np.argsort(d, kind="stable")[:k]
        return js[np.isfinite(d[js])]

    def costs(self, I: np.ndarray, J: np.ndarray, union: bool) -> tuple[np.ndarray, np.ndarray]:
        """(k,) volume each merge of boxes I (k,) with J (k,) adds, and whether it is exact (k,): over
        the pair's union; with union, a lower bound of what it adds to the union of all live boxes
        (exact where no third box comes near and the pair's shared volume is exact: union.py)."""
        aligned = _aligned(self.yaws[I], self.yaws[J], self.upright[I] & self.upright[J])
        y = np.c_[self.yaws[I], self.yaws[J], np.zeros(len(I))]
        fit = hull_fits(np.concatenate([self.corners[I], self.corners[J]], axis=1), y)
        cost = np.prod(fit[2], axis=1) - self.vols[I] - self.vols[J] + \
            _overlaps(self.corners[I], self.yaws[I], self.corners[J], aligned)
        if self.weigh is not None:
            cost = cost * self._weighed_share(I, J, fit, LATTICE if union else _WEIGH_LATTICE)
        if not union:
            return cost, np.ones(len(I), bool)
        apart = np.any((self.lo[J] > self.hi[I]) | (self.hi[J] < self.lo[I]), axis=1)
        # what third boxes may hold of the merged box: a bound from bounding boxes
        bound = third_bound(I, J, fit, self.live)
        return np.where(bound > 0, np.maximum(cost - bound, 0.0), cost), (aligned | apart) & (bound <= 0)

    def _weighed_share(self, I: np.ndarray, J: np.ndarray, fit, shape: tuple) -> np.ndarray:
        """(k,) the mean weight (nearness.weights) of the lattice points (shape (3,)) of the merged
        boxes fit = (yaw, centre, size) (k,) outside both boxes I (k,) and J (k,): what a unit of the
        volume they add costs (1 where the lattice finds none outside: a gap thinner than its step)."""
        pts = lattice(*fit, shape=shape)
        out = ~inside(pts, self.Rs[I], self.centres[I], self.halves[I]) & \
            ~inside(pts, self.Rs[J], self.centres[J], self.halves[J])
        n_out = out.sum(axis=1)
        return np.where(n_out > 0, np.sum(out * self.weigh(pts), axis=1) / np.maximum(n_out, 1), 1.0)

    def exact_costs(self, I: np.ndarray, J: np.ndarray) -> np.ndarray:
        """(k,) empty volume each merge of I (k,) with J (k,) adds to the union of all live boxes."""
        aligned = _aligned(self.yaws[I], self.yaws[J], self.upright[I] & self.upright[J])
        shared = _overlaps(self.corners[I], self.yaws[I], self.corners[J], aligned)
        return merge_costs(I, J, self.vols, shared, aligned, self.corners, self.yaws, self.live, self.weigh)[0]


def _push(heap: list, pool: _Pool, I: np.ndarray, J: np.ndarray, cost: np.ndarray, exact: np.ndarray,
          step: float) -> None:
    rank, tie = merge_keys(cost, 0.5 * (pool.centres[I] + pool.centres[J]), step)
    for r, t, c, i, j, ex in zip(rank.tolist(), tie.tolist(), cost.tolist(), I.tolist(), J.tolist(), exact.tolist()):
        heapq.heappush(heap, (r, t, c, i, j, ex))


_REFINE_BATCH = 64
_WEIGH_LATTICE = (4, 4, 2)   # the pair phase's near-space weights (many candidates; the union phase: union.LATTICE)
_UNION_FROM = 2           # union-aware costs once at most this many times max_boxes are left


def _refine_top(heap: list, pool: _Pool, step: float) -> None:
    """The exact costs of the inexact candidates at the top of the heap, a batch at a time (each of
    them would be refined before any merge past it; one vectorised call for all)."""
    I, J = [], []
    while heap and not heap[0][5] and len(I) < _REFINE_BATCH:
        _, _, _, i, j, _ = heapq.heappop(heap)
        if pool.alive[i] and pool.alive[j]:
            I.append(i)
            J.append(j)
    if I:
        I, J = np.array(I), np.array(J)
        _push(heap, pool, I, J, pool.exact_costs(I, J), np.ones(len(I), bool), step)


def merge_to_budget(boxes: list[Box], cfg: ObstaclesConfig, near: NearCells | None = None) -> tuple[list[Box], dict]:
    """Merge cheapest-first (merge_keys: by cost classes of [obstacles] budget_cost_step) until
    len <= cfg.max_boxes (and pairs that cost no volume at all); returns (boxes, stats: boxes
    before, merges, added volume m3, whether the budget was met). near: where empty space costs
    budget_near_weight (nearness.py; None: all alike)."""
    n0, v0 = len(boxes), float(sum(b.volume for b in boxes))
    pool = _Pool(boxes, near, cfg.budget_near_weight)
    step = cfg.budget_cost_step
    heap: list = []          # (rank, tie-break, cost or a lower bound of it, i, j, whether exact)
    # the union-aware cost where it matters: the last merges, of large boxes that crowd each other
    # (early on, small boxes seldom overlap a third one, and the pair's union is the cost)
    union_from = _UNION_FROM * cfg.max_boxes
    union = cfg.budget_union and len(pool.boxes) <= union_from

    def push(i: int) -> None:
        js = pool.neighbours(i, cfg.merge_neighbours)
        if len(js):
            I = np.full(len(js), i)
            _push(heap, pool, I, js, *pool.costs(I, js, union), step)

    for i in range(len(pool.boxes)):
        push(i)
    count, added, merges = len(pool.boxes), 0.0, 0
    while count > 1:
        if cfg.budget_union and not union and count <= union_from:
            union = True
            heap.clear()
        if not heap and count > cfg.max_boxes:
            # every candidate of the live boxes went stale: pair them afresh
            for i in np.flatnonzero(pool.alive):
                push(int(i))
        if not heap:
            break
        _, _, cost, i, j, exact = heap[0]
        if count <= cfg.max_boxes and cost > 0:
            break
        if not exact:
            _refine_top(heap, pool, step)
            continue
        heapq.heappop(heap)
        if not (pool.alive[i] and pool.alive[j]):
            continue
        if cfg.max_excess_m3 > 0 and added + cost > cfg.max_excess_m3 and count > cfg.max_boxes:
            warn(f"{count} boxes: reaching max_boxes = {cfg.max_boxes} would add more than "
                 f"max_excess_m3 = {cfg.max_excess_m3} m3 of empty space")
            break
        k = pool.merge(i, j)
        added += max(cost, 0.0)
        merges += 1
        count -= 1
        push(k)
    out = [b for b, a in zip(pool.boxes, pool.alive) if a]
    if merges and cfg.budget_regroup_rounds > 0:
        out = regroup(boxes, [g for g, a in zip(pool.groups, pool.alive) if a], near, cfg.budget_near_weight,
                      2 * cfg.grid, cfg.budget_regroup_rounds)
    # what the budget cost, as the report says it: the growth of the boxes' union (their summed
    # volume counts the overlaps the union-aware merges make on purpose), on a 2-cell lattice
    cell = 2 * cfg.grid
    u0 = union_volume(boxes, cell)
    u1 = union_volume(out, cell) if merges else u0
    return out, {"boxes_before_budget": n0, "merges": merges, "volume_before_budget_m3": v0,
                 "union_before_budget_m3": u0, "box_union_m3": u1, "budget_added_m3": u1 - u0,
                 "budget_added_empty_m3": added, "budget_met": len(out) <= cfg.max_boxes}
