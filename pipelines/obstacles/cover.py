"""Boxes joined: thin pieces bridged up to what stands on them, stacked pieces of one object merged."""
from __future__ import annotations

import heapq
import itertools

import numpy as np

from scanmap.config import ObstaclesConfig

from .boxes import Box, hull_box, yaw_of

# heights are multiples of the grid (the height cuts): boxes that touch must not differ by rounding,
# or two map frames of one cell bridge differently (issue 20)
EPS_M = 1e-9


def _footprints(boxes: list[Box], tol: float, rows: list[Box] | None = None) -> np.ndarray:
    """(m, n) bool: [i, j] whether box j's centre lies in the footprint (grown by tol) of box i of
    `rows` (default: the boxes themselves)."""
    rows = boxes if rows is None else rows
    C = np.array([b.T[:2, 3] for b in boxes])
    Ci = np.array([b.T[:2, 3] for b in rows])
    R = np.array([b.T[:2, :2] for b in rows])
    half = np.array([0.5 * b.size[:2] for b in rows])
    d = C[None, :, :] - Ci[:, None, :]                              # (m, n, 2)
    q0 = d[..., 0] * R[:, None, 0, 0] + d[..., 1] * R[:, None, 1, 0]  # j's centre along i's x axis
    q1 = d[..., 0] * R[:, None, 0, 1] + d[..., 1] * R[:, None, 1, 1]
    return (np.abs(q0) <= half[:, None, 0] + tol) & (np.abs(q1) <= half[:, None, 1] + tol)


def bridge_gaps(boxes: list[Box], cfg: ObstaclesConfig) -> None:
    """Close vertical gaps above thin pieces (in place, floor frame, before the margin).

    A thin table leg is nearly all depth edge: the map holds it in pieces, and the stretches between
    them (and up to the table top) belong to the leg too. A thin piece (both horizontal sides <=
    bridge_max_width) is extended up to the bottom of the nearest box above it, at most bridge_max_gap
    away, that stands over it (either box's centre inside the other's footprint)."""
    if not boxes:
        return
    over = _footprints(boxes, cfg.grid)
    over |= over.T
    bottoms = np.array([b.z_range[0] for b in boxes])
    above_ok = np.array([b.kind not in ("oriented", "wall") for b in boxes])
    for i, b in enumerate(boxes):
        if b.kind not in ("yaw", "small") or max(b.size[0], b.size[1]) > cfg.bridge_max_width:
            continue
        lo, top = b.z_range
        gap = bottoms - top
        ok = above_ok & over[i] & (gap > EPS_M) & (gap <= cfg.bridge_max_gap)
        ok[i] = False
        if ok.any():
            b.set_z_range(lo, top + float(gap[ok].min()))


def _stack_merge(a: Box, b: Box, cfg: ObstaclesConfig) -> tuple[float, Box] | None:
    """(volume ratio, merged box) of two stacked gravity-aligned boxes of one object, or None
    (the footprint test is the caller's)."""
    (a0, a1), (b0, b1) = a.z_range, b.z_range
    if a0 > b1 + cfg.grid + EPS_M or b0 > a1 + cfg.grid + EPS_M:
        return None
    dy = abs(np.degrees(yaw_of(a.T)) % 90 - np.degrees(yaw_of(b.T)) % 90)
    if min(dy, 90 - dy) > cfg.merge_max_yaw_deg:
        return None
    big = a if a.volume >= b.volume else b
    m = hull_box(a, b, yaw_of(big.T))
    ratio = np.prod(m.size + cfg.grid) / (np.prod(a.size + cfg.grid) + np.prod(b.size + cfg.grid))
    return (float(ratio), m) if ratio <= 1 + cfg.merge_gain else None


def _holds_either(C: np.ndarray, R: np.ndarray, H: np.ndarray, k: int, js: np.ndarray) -> np.ndarray:
    """(m,) bool: whether box k's footprint holds box j's centre or j's holds k's, for the boxes js
    (m,); C (n, 2) centres, R (n, 2, 2) footprint rotations, H (n, 2) half sizes (as _footprints)."""
    d = C[js] - C[k]
    in_k = np.all(np.abs(d @ R[k]) <= H[k], axis=1)
    in_j = np.all(np.abs(np.einsum("mi,mij->mj", -d, R[js])) <= H[js], axis=1)
    return in_k | in_j


def merge_stacked(boxes: list[Box], cfg: ObstaclesConfig) -> list[Box]:
    """Merge gravity-aligned boxes stacked on one another into one where the box around both is hardly
    larger than the two (<= 1 + merge_gain times their volumes).

    A face's base seen through multipath recedes a few centimetres, and a cut there leaves the lower
    box narrower than the object; a leg held in pieces by the map is one leg. A table top over its legs
    is not merged: the box around both is many times their volume. Greedy, best pair first (a heap;
    pairs are only those whose footprints hold each other's centre).
    """
    pool = list(boxes)
    alive = [b.kind in ("yaw", "small") for b in pool]
    heap: list[tuple[float, int, int, int]] = []
    merged: dict[int, Box] = {}
    serial = itertools.count()

    z = np.array([b.z_range for b in pool] + [(0.0, 0.0)] * len(pool))    # room for the merged boxes
    yaw = np.array([np.degrees(yaw_of(b.T)) % 90 for b in pool] + [0.0] * len(pool))
    C, R, H = np.zeros((2 * len(pool), 2)), np.zeros((2 * len(pool), 2, 2)), np.zeros((2 * len(pool), 2))

    def enter(k: int, b: Box) -> None:
        z[k], yaw[k] = b.z_range, np.degrees(yaw_of(b.T)) % 90
        C[k], R[k], H[k] = b.T[:2, 3], b.T[:2, :2], 0.5 * b.size[:2]

    for k, b in enumerate(pool):
        enter(k, b)

    def offer(i: int, js) -> None:
        js = np.asarray(js, np.int64)
        # _stack_merge's cheap tests first, on all the candidates at once
        dy = np.abs(yaw[js] - yaw[i])
        ok = (z[js, 0] <= z[i, 1] + cfg.grid) & (z[i, 0] <= z[js, 1] + cfg.grid) & \
            (np.minimum(dy, 90 - dy) <= cfg.merge_max_yaw_deg)
        for j in js[ok]:
            r = _stack_merge(pool[i], pool[int(j)], cfg)
            if r is not None:
                key = next(serial)
                merged[key] = r[1]
                heapq.heappush(heap, (r[0], min(i, int(j)), max(i, int(j)), key))

    if sum(alive) >= 2:
        idx = np.flatnonzero(alive)
        fp = _footprints([pool[i] for i in idx], 0.0)
        fp |= fp.T
        pairs = np.nonzero(np.triu(fp, 1))
        for a in np.unique(pairs[0]):
            offer(int(idx[a]), idx[pairs[1][pairs[0] == a]])
    while heap:
        _, i, j, key = heapq.heappop(heap)
        if not (alive[i] and alive[j]):
            continue
        alive[i] = alive[j] = False
        pool.append(merged.pop(key))
        alive.append(True)
        k = len(pool) - 1
        enter(k, pool[k])
        live = np.flatnonzero(alive[:-1])
        if len(live):
            offer(k, live[_holds_either(C, R, H, k, live)])
    keep = [b.kind not in ("yaw", "small") for b in boxes] + [False] * (len(pool) - len(boxes))
    return [b for b, a, k in zip(pool, alive, keep) if a or k]
