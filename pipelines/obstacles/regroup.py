"""The budget's box set improved by moves between its groups: the greedy merges (budget.py) are never
undone, so two stool legs joined early stay joined while a later merge spans the free space between
two far pieces; and a box merged pairwise round boxes of other yaws grows with every step.

Each final box is the hull of a group of the boxes before the budget (its leaves; a hull of all
their corners holds them all: nothing is uncovered). Refit: each group's box is the smallest
gravity-aligned hull of its leaves' corners over its leaves' yaws and the floor frame's. Moves: a
group is split in two (its leaves ordered along one axis, the cut that leaves the least volume) and
two other neighbouring groups (or one half and a neighbour) are merged, so the count stays; a move
is taken where it shrinks the weighed volume of the boxes' union (far space counts in full, space
near an occupied point budget_near_weight: nearness.py). A lattice of cells with a count of the
boxes holding each ranks the candidate moves; a cell counts whole or not at all, so a gap thinner
than a cell reads as less space than it holds, and a move is kept only where the exact volumes
(exact.py) agree: the exact change of the union, its near share from the lattice.
"""
from __future__ import annotations

import numpy as np

from .boxes import Box, yaw_of, yaw_pose
from .exact import union_change_exact
from .nearness import NearCells, weights
from .union import hull_fits

_MAX_CELLS = 1 << 24      # lattice cells at most (coarser cells above)
_MERGE_TRIES = 4          # the cheapest merges (by their pair cost) tried exactly per split
_SHRINK = -1e-9           # m3: a move must shrink the weighed union by more than this (float noise)


def group_box(leaves: list[Box], group: np.ndarray) -> Box:
    """The smallest gravity-aligned box around the corners of leaves[group] over their yaws and 0;
    a single leaf is itself."""
    if len(group) == 1:
        return leaves[int(group[0])]
    corners = np.concatenate([leaves[int(i)].corners() for i in group])
    yaws = np.unique(np.round([yaw_of(leaves[int(i)].T) % (np.pi / 2) for i in group] + [0.0], 6))
    yaw, centre, size = (a[0] for a in hull_fits(corners[None], yaws[None]))
    return Box(yaw_pose(float(yaw), centre), size, "yaw", np.concatenate([leaves[int(i)].members for i in group]))


class _Lattice:
    """Cells of `cell` m over bounds lo..hi (3,), each with its weight and a count of the boxes holding it."""

    def __init__(self, lo: np.ndarray, hi: np.ndarray, cell: float, near: NearCells | None, near_weight: float):
        while np.prod(np.ceil((hi - lo) / cell) + 1) > _MAX_CELLS:
            cell *= 2
        self.cell, self.lo = cell, lo
        self.shape = (np.ceil((hi - lo) / cell) + 1).astype(np.int64)
        self.count = np.zeros(int(np.prod(self.shape)), np.int32)
        # each cell's weight once, a z column at a time (bounded memory)
        self.weight = np.ones(len(self.count), np.float32)
        self.near_weight = near_weight if near is not None else 1.0
        if near is not None:
            w = self.weight.reshape(self.shape)
            ij = np.stack(np.meshgrid(np.arange(self.shape[0]), np.arange(self.shape[1]), indexing="ij"), -1)
            for k in range(self.shape[2]):
                centres = lo + (np.concatenate([ij, np.full(ij.shape[:2] + (1,), k)], -1) + 0.5) * cell
                w[:, :, k] = weights(near, centres, near_weight)

    def cells(self, b: Box) -> tuple[np.ndarray, np.ndarray]:
        """(flat indices (k,), weights (k,)) of the cells whose centres lie in box b."""
        c = b.corners()
        a = np.clip(np.floor((c.min(axis=0) - self.lo) / self.cell).astype(np.int64), 0, self.shape - 1)
        z = np.clip(np.ceil((c.max(axis=0) - self.lo) / self.cell).astype(np.int64), 0, self.shape - 1)
        ijk = np.stack(np.meshgrid(*[np.arange(p, q + 1) for p, q in zip(a, z)], indexing="ij"), -1).reshape(-1, 3)
        ijk = ijk[b.contains(self.lo + (ijk + 0.5) * self.cell)]
        idx = np.ravel_multi_index(ijk.T, self.shape)
        return idx, self.weight[idx]

    def change(self, removed: list, added: list) -> tuple[float, float]:
        """Apply removing and adding boxes' cells ((idx, w) pairs of cells()) to the counts; the
        weighed volume it adds to the boxes' union and the part of it near occupied points,
        unweighed (m3 both; < 0: it shrinks)."""
        delta, near = 0.0, 0.0
        for idx, w in removed:          # a box's cells are distinct: plain fancy indexing counts them
            self.count[idx] -= 1
            freed = w[self.count[idx] == 0]
            delta, near = delta - float(np.sum(freed)), near - float(np.sum(freed < 1))
        for idx, w in added:
            taken = w[self.count[idx] == 0]
            delta, near = delta + float(np.sum(taken)), near + float(np.sum(taken < 1))
            self.count[idx] += 1
        return delta * self.cell ** 3, near * self.cell ** 3


def _bounds_along(leaves: list[Box], group: np.ndarray, yaws: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) (k, y, 3) of each leaf's corners in the frames turned by yaws (y,)."""
    c = np.stack([leaves[int(i)].corners() for i in group])                # (k, 8, 3)
    cs, sn = np.cos(yaws)[None, :, None], np.sin(yaws)[None, :, None]
    x, y, z = c[:, None, :, 0], c[:, None, :, 1], np.broadcast_to(c[:, None, :, 2], (len(c), len(yaws), 8))
    q = np.stack([x * cs + y * sn, -x * sn + y * cs, z], axis=-1)          # (k, y, 8, 3)
    return q.min(axis=2), q.max(axis=2)


def best_split(leaves: list[Box], group: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """The cut of a group (k >= 2 leaf indices) in two along x, y or z of the leaves' centres that
    leaves the least summed volume of the two hulls (each over the group's yaws and 0), or None."""
    if len(group) < 2:
        return None
    yaws = np.unique(np.round([yaw_of(leaves[int(i)].T) % (np.pi / 2) for i in group] + [0.0], 6))
    lo, hi = _bounds_along(leaves, group, yaws)
    centres = np.array([leaves[int(i)].T[:3, 3] for i in group])
    best, out = np.inf, None
    for ax in range(3):
        o = np.argsort(centres[:, ax], kind="stable")
        # the hulls of every prefix and suffix of the order at once: running minima and maxima
        pre = np.prod(np.maximum.accumulate(hi[o], axis=0) - np.minimum.accumulate(lo[o], axis=0), axis=2).min(axis=1)
        suf = np.prod(np.maximum.accumulate(hi[o][::-1], axis=0) - np.minimum.accumulate(lo[o][::-1], axis=0), axis=2).min(axis=1)[::-1]
        v = pre[:-1] + suf[1:]
        k = int(np.argmin(v))
        if v[k] < best - 1e-12:
            best, out = float(v[k]), (group[o[:k + 1]], group[o[k + 1:]])
    return out


class _Groups:
    """The live groups of leaves, their boxes and lattice cells (index = slot; None: gone)."""

    def __init__(self, leaves: list[Box], groups: list[np.ndarray], lat: _Lattice):
        self.leaves, self.lat = leaves, lat
        self.groups: list = []
        self.boxes: list = []
        self.cells: list = []
        self.centres = np.zeros((0, 3))
        for g in groups:
            self.add(np.asarray(g, np.int64))
        lat.change([], [c for c in self.cells])

    def add(self, g: np.ndarray, box: Box | None = None) -> int:
        b = group_box(self.leaves, g) if box is None else box
        self.groups.append(g)
        self.boxes.append(b)
        self.centres = np.vstack([self.centres, b.T[:3, 3]])
        self.cells.append(self.lat.cells(b))
        return len(self.groups) - 1

    def live(self) -> np.ndarray:
        return np.flatnonzero([g is not None for g in self.groups])

    def nearest(self, i: int, among: np.ndarray, k: int) -> np.ndarray:
        """The k slots of `among` whose boxes' centres lie nearest box i's (i itself left out)."""
        among = among[among != i]
        if not len(among):
            return among
        d = np.linalg.norm(self.centres[among] - self.centres[i], axis=1)
        return among[np.argsort(d, kind="stable")[:k]]

    def drop(self, slots) -> None:
        for s in slots:
            self.groups[s] = self.boxes[s] = self.cells[s] = None


def _move_slots(g: int, halves: tuple[int, int], pair: tuple[int, int], m: int) -> tuple[list, list]:
    """The slots (removed, added) of the move: group g split into halves, pair merged into m.
    A half merged at once was never counted: only g and the other groups leave."""
    return [g] + [s for s in pair if s not in halves], [s for s in halves if s not in pair] + [m]


def _move_cells(gs: _Groups, g: int, halves: tuple[int, int], pair: tuple[int, int], m: int) -> tuple[list, list]:
    """The lattice cells (removed, added) of the move (_move_slots)."""
    removed, added = _move_slots(g, halves, pair, m)
    return [gs.cells[s] for s in removed], [gs.cells[s] for s in added]


def _exact_gain(gs: _Groups, g: int, halves: tuple[int, int], pair: tuple[int, int], m: int,
                others: np.ndarray, near_delta: float) -> float | None:
    """The weighed change (m3) of the boxes' union the move makes, from the exact change of the union
    (exact.py) less what its near part (near_delta, from the lattice) saves by its lower weight;
    None where it cannot be had exactly (a box that counts is not gravity-aligned)."""
    removed, added = _move_slots(g, halves, pair, m)
    rest = [gs.boxes[s] for s in others.tolist() if s not in pair]
    exact = union_change_exact([gs.boxes[s] for s in removed], [gs.boxes[s] for s in added], rest)
    if exact is None:
        return None
    return exact - (1.0 - gs.lat.near_weight) * near_delta


def _try_split(gs: _Groups, g: int, near_k: int) -> bool:
    """Split group g and merge the pair that costs least instead, where that shrinks the weighed
    union; whether it did."""
    cut = best_split(gs.leaves, gs.groups[g])
    if cut is None:
        return False
    a, b = gs.add(cut[0]), gs.add(cut[1])
    others = gs.live()
    others = others[(others != g) & (others != a) & (others != b)]
    pairs = {(min(x, y), max(x, y)) for x in (a, b) for y in gs.nearest(x, others, near_k)}
    if len(others) > 1:
        # each other box with its nearest other box, by centre (one distance matrix)
        d = np.linalg.norm(gs.centres[others][:, None] - gs.centres[others][None], axis=2)
        np.fill_diagonal(d, np.inf)
        pairs |= {(min(x, y), max(x, y)) for x, y in zip(others.tolist(), others[np.argmin(d, axis=1)].tolist())}
    # the pairs ranked by their boxes' hull over their volumes (one vectorised fit), the cheapest
    # _MERGE_TRIES tried exactly
    if not pairs:                   # no other box to merge: a split would add one
        gs.drop([a, b])
        return False
    pairs = sorted(pairs)
    P, Q = [gs.boxes[p] for p, _ in pairs], [gs.boxes[q] for _, q in pairs]
    corners = np.stack([np.vstack([x.corners(), y.corners()]) for x, y in zip(P, Q)])
    yaws = np.array([[yaw_of(x.T), yaw_of(y.T), 0.0] for x, y in zip(P, Q)])
    cost = np.prod(hull_fits(corners, yaws)[2], axis=1) - np.array([x.volume + y.volume for x, y in zip(P, Q)])
    est = [pairs[k] for k in np.argsort(cost, kind="stable")[:_MERGE_TRIES]]
    best, best_pair = _SHRINK, None
    for p, q in est:
        m = gs.add(np.concatenate([gs.groups[p], gs.groups[q]]))
        removed, added = _move_cells(gs, g, (a, b), (p, q), m)
        delta, near_delta = gs.lat.change(removed, added)
        gs.lat.change(added, removed)
        if delta < _SHRINK:
            # the lattice screens; the exact volumes must agree that the move shrinks the union
            delta = _exact_gain(gs, g, (a, b), (p, q), m, others, near_delta)
            delta = np.inf if delta is None else delta
        if delta < best:
            if best_pair is not None:
                gs.drop([best_pair[2]])
            best, best_pair = delta, (p, q, m)
        else:
            gs.drop([m])
    if best_pair is None:
        gs.drop([a, b])
        return False
    p, q, m = best_pair
    gs.lat.change(*_move_cells(gs, g, (a, b), (p, q), m))
    gs.drop({g, p, q})
    return True


def regroup(leaves: list[Box], groups: list[np.ndarray], near: NearCells | None, near_weight: float,
            cell: float, rounds: int, near_k: int = 4) -> list[Box]:
    """The boxes of groups (lists of indices into leaves (the boxes before the budget)) refitted,
    then improved by split-and-merge moves (the module's docstring), at most `rounds` passes over
    the groups (largest box first), on a lattice of `cell` m; the same count of boxes."""
    corners = np.concatenate([b.corners() for b in leaves])
    lat = _Lattice(corners.min(axis=0) - cell, corners.max(axis=0) + cell, cell, near, near_weight)
    gs = _Groups(leaves, groups, lat)
    for _ in range(rounds):
        moved = False
        for g in sorted(gs.live(), key=lambda s: -gs.boxes[s].volume):
            if gs.groups[g] is not None and len(gs.groups[g]) > 1:
                moved |= _try_split(gs, int(g), near_k)
        if not moved:
            break
    return [gs.boxes[s] for s in gs.live()]
