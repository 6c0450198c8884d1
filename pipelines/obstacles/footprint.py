"""A piece whose footprint is an L, a U or a ring of panels becomes a few boxes that leave its open
inside free: a cover of its footprint by rectangles.

The cross of corners.py cuts four free corners; a U of three panels round a machine, or an L with
a machine in its corner, has its free space in the middle of a side, and its box holds all of it
(0.56 of a clutter cell's 0.60 m3 of excess). Here the footprint is an occupancy grid of about
[obstacles] grid in the piece's box frame:
- must: the cells holding its points (a one-cell closing joins sparse samples; enclosed holes are
  filled: the inside of a box seen all round is not free space a planner can reach);
- free: the connected regions of the other cells where the cameras saw something lower than the
  piece's bottom (the floor in a U's inside) in at least footprint_seen_share of them (the rest is
  the shadow of the panels), or whose bordering surface faces into them in at least
  footprint_faced_share of its side-facing points: a panel's inner face was seen from the region or
  through it (a tall guard's inside, looked into through its open side from too far or too high
  to see its floor). The inside of a box seen from one corner has nothing seen under it and no
  face turned to it: it stays in, like every other region (and were the floor seen there, its faces
  that border it face away from it: corners.py's test of what lies behind a seen surface).
The must cells are covered greedily by maximal rectangles (each the largest all-must rectangle of
the cells still uncovered, grown while a whole row or column of must cells borders it), the
rectangles merged by least added area down to [obstacles] footprint_max_parts, and the piece is
replaced by their boxes (its full height) where that saves corner_cut_gain of its footprint.
"""
from __future__ import annotations

import numpy as np

from scanmap.config import ObstaclesConfig

from .boxes import Box, yaw_of, yaw_pose
from .pieces import cell_keys

_MAX_CELLS = 96      # footprint cells along a piece's longer side at most


class LowGrid:
    """The lowest height seen (floor frame) per horizontal cell of size `cell`, over all map points
    p_F (n, 3): what the cameras saw under a piece, looked up by position."""

    def __init__(self, p_F: np.ndarray, cell: float):
        ij = np.floor(p_F[:, :2] / cell).astype(np.int64)
        keys = cell_keys(np.c_[ij, np.zeros(len(ij), np.int64)])
        order = np.argsort(keys, kind="stable")
        k = keys[order]
        first = np.flatnonzero(np.r_[True, k[1:] != k[:-1]]) if len(k) else np.zeros(0, np.int64)
        self.keys, self.cell = k[first], cell
        self.low = np.minimum.reduceat(p_F[order, 2], first) if len(k) else np.zeros(0)

    def lowest(self, xy: np.ndarray) -> np.ndarray:
        """(m,) lowest height seen in the cell of each position xy (m, 2) (inf where nothing)."""
        ij = np.floor(xy / self.cell).astype(np.int64)
        k = cell_keys(np.c_[ij, np.zeros(len(ij), np.int64)])
        pos = np.minimum(np.searchsorted(self.keys, k), max(0, len(self.keys) - 1))
        hit = (self.keys[pos] == k) if len(self.keys) else np.zeros(len(k), bool)
        return np.where(hit, self.low[pos] if len(self.low) else np.inf, np.inf)


def largest_rect(A: np.ndarray) -> tuple[int, int, int, int, int]:
    """The largest all-True rectangle of a 2D bool grid A (nu, nv): (i0, i1, j0, j1, area), rows
    i0..i1-1 and columns j0..j1-1 (area 0 where A holds none). Every row pair at once: (nu, nu, nv)."""
    nu, nv = A.shape
    P = np.r_[np.zeros((1, nv), np.int32), np.cumsum(A, axis=0, dtype=np.int32)]
    h = np.arange(1, nu + 1)
    i0 = np.arange(nu)[:, None]
    i1 = i0 + h[None, :]                                               # (nu, nu): exclusive end
    valid = i1 <= nu
    full = (P[np.minimum(i1, nu)] - P[:nu, None, :]) == h[None, :, None]      # (nu, nu, nv)
    full &= valid[:, :, None]
    run = np.zeros((nu, nu), np.int32)
    best = (0, 0, 0, 0, 0)
    best_area = np.zeros((nu, nu), np.int64)
    best_end = np.zeros((nu, nu), np.int64)
    for j in range(nv):   # runs of full columns, per row pair (nv steps, each over all pairs)
        run = np.where(full[:, :, j], run + 1, 0)
        area = run * h[None, :]
        better = area > best_area
        best_area = np.where(better, area, best_area)
        best_end = np.where(better, j + 1, best_end)
    a, k = np.unravel_index(int(np.argmax(best_area)), best_area.shape)
    if best_area[a, k] > 0:
        w = int(best_area[a, k] // h[k])
        best = (int(a), int(a + h[k]), int(best_end[a, k] - w), int(best_end[a, k]), int(best_area[a, k]))
    return best


def _grow(r: list[int], must: np.ndarray) -> list[int]:
    """Rectangle r = [i0, i1, j0, j1] grown on each side while the bordering row or column is all must."""
    nu, nv = must.shape
    grown = True
    while grown:
        grown = False
        if r[0] > 0 and must[r[0] - 1, r[2]:r[3]].all():
            r[0] -= 1; grown = True
        if r[1] < nu and must[r[1], r[2]:r[3]].all():
            r[1] += 1; grown = True
        if r[2] > 0 and must[r[0]:r[1], r[2] - 1].all():
            r[2] -= 1; grown = True
        if r[3] < nv and must[r[0]:r[1], r[3]].all():
            r[3] += 1; grown = True
    return r


def rect_cover(must: np.ndarray, max_rects: int) -> list[list[int]] | None:
    """Maximal rectangles [i0, i1, j0, j1] covering every True cell of must (nu, nv), or None where
    that takes more than max_rects (a ragged footprint: not worth the boxes)."""
    todo = must.copy()
    rects: list[list[int]] = []
    while todo.any():
        if len(rects) >= max_rects:
            return None
        rows, cols = np.flatnonzero(todo.any(axis=1)), np.flatnonzero(todo.any(axis=0))
        a, c = rows[0], cols[0]                 # on the bounding box of what is left: slivers are cheap
        i0, i1, j0, j1, _ = largest_rect(todo[a:rows[-1] + 1, c:cols[-1] + 1])
        r = _grow([i0 + a, i1 + a, j0 + c, j1 + c], must)
        todo[r[0]:r[1], r[2]:r[3]] = False
        rects.append(r)
    return rects


def merge_rects(rects: list[list[int]], shape: tuple[int, int], max_parts: int, free_ok: float) -> list[list[int]]:
    """Rectangles [i0, i1, j0, j1] (on a grid of `shape`) merged pairwise into their bounding
    rectangle, the pair that adds the fewest cells to the union of all first, while more than
    max_parts remain or a merge adds at most free_ok cells. Each step: every pair's cost at once
    from a summed-area table of the uncovered cells."""
    R = np.array(rects, np.int64).reshape(-1, 4)
    while len(R) > 1:
        cover = np.zeros(shape, bool)
        for i0, i1, j0, j1 in R:
            cover[i0:i1, j0:j1] = True
        S = np.zeros((shape[0] + 1, shape[1] + 1), np.int64)
        S[1:, 1:] = np.cumsum(np.cumsum(~cover, axis=0), axis=1)
        a, b = np.triu_indices(len(R), 1)
        H = np.c_[np.minimum(R[a, 0], R[b, 0]), np.maximum(R[a, 1], R[b, 1]),
                  np.minimum(R[a, 2], R[b, 2]), np.maximum(R[a, 3], R[b, 3])]
        cost = S[H[:, 1], H[:, 3]] - S[H[:, 0], H[:, 3]] - S[H[:, 1], H[:, 2]] + S[H[:, 0], H[:, 2]]
        k = int(np.argmin(cost))
        if len(R) <= max_parts and cost[k] > free_ok:
            break
        keep = np.ones(len(R), bool)
        keep[[a[k], b[k]]] = False
        R = np.vstack([R[keep], H[k:k + 1]])
    return R.tolist()


def _rim_cosines(region: np.ndarray, occ: np.ndarray, uv: np.ndarray, nrm: np.ndarray, half, cell) -> np.ndarray | None:
    """Cosines between the horizontal normals of the side-facing points (uv (m, 2), nrm (m, 2)) in the
    occupied cells next to a region (nu, nv) bool of the footprint and their directions to the
    region's centre: (k,), or None where fewer than 5 such points border it."""
    from scipy import ndimage

    rim = ndimage.binary_dilation(region, np.ones((3, 3), bool)) & occ
    iu = np.clip(np.floor((uv[:, 0] + half[0]) / cell[0]).astype(int), 0, occ.shape[0] - 1)
    iv = np.clip(np.floor((uv[:, 1] + half[1]) / cell[1]).astype(int), 0, occ.shape[1] - 1)
    near = rim[iu, iv] & (np.linalg.norm(nrm, axis=1) > 0.7)
    if near.sum() < 5:
        return None
    ci, cj = np.nonzero(region)
    centre = np.array([-half[0] + (ci.mean() + 0.5) * cell[0], -half[1] + (cj.mean() + 0.5) * cell[1]])
    d = centre - uv[near]
    return np.einsum("ij,ij->i", nrm[near], d) / np.maximum(np.linalg.norm(nrm[near], axis=1) * np.linalg.norm(d, axis=1), 1e-9)


def _behind(cos: np.ndarray | None, behind_cos: float, facing_share: float) -> bool:
    """Whether a region lies behind the surface that borders it (cos: _rim_cosines): its side-facing
    points face away from its centre (median cosine below -behind_cos), as a box's faces seen from
    outside do, and fewer than facing_share of them face it (cosine above behind_cos). A map normal
    points to the camera that saw it: a thin panel's inner face, seen from the region, shares its
    cells with the outer face, which is seen more often (from the camera's loop round the cell) and
    carries the median; a box's unseen inside has no point that faces it."""
    return cos is not None and bool(np.median(cos) < -behind_cos and np.mean(cos > behind_cos) < facing_share)


def _faced(cos: np.ndarray | None, behind_cos: float) -> float:
    """The share of a region's bordering side-facing points that face it (cos: _rim_cosines)."""
    return 0.0 if cos is None else float(np.mean(cos > behind_cos))


def footprint_grid(box: Box, uv: np.ndarray, low: LowGrid, cfg: ObstaclesConfig, z_bottom: float,
                   nrm: np.ndarray | None = None):
    """(must (nu, nv) bool, cell sizes (gu, gv)) of a piece's footprint in its box frame: uv (m, 2)
    its points there, nrm (m, 2) their normals' horizontal part there (optional); a region of cells
    without points is free where the cameras saw lower than z_bottom in enough of it, and it is not
    behind the surface next to it."""
    from scipy import ndimage

    hu, hv = 0.5 * box.size[:2]
    # largest_rect holds (nu, nu, nv) cells: a large piece gets coarser cells, not gigabytes
    cell = max(cfg.grid, 2 * max(hu, hv) / _MAX_CELLS)
    nu, nv = max(1, int(np.ceil(2 * hu / cell))), max(1, int(np.ceil(2 * hv / cell)))
    H, _, _ = np.histogram2d(uv[:, 0], uv[:, 1], bins=[nu, nv], range=[[-hu, hu], [-hv, hv]])
    occ = H > 0
    pad = np.pad(occ, 1)
    occ = ndimage.binary_closing(pad, np.ones((3, 3), bool))[1:-1, 1:-1] | occ
    occ = ndimage.binary_fill_holes(occ)
    gu, gv = 2 * hu / nu, 2 * hv / nv
    cu, cv = np.meshgrid(-hu + (np.arange(nu) + 0.5) * gu, -hv + (np.arange(nv) + 0.5) * gv, indexing="ij")
    xy = np.c_[cu.ravel(), cv.ravel()] @ box.T[:2, :2].T + box.T[:2, 3]
    seen_below = (low.lowest(xy) < z_bottom - 0.5 * cfg.grid).reshape(nu, nv) & ~occ
    # a region without points where the floor was seen in a good share of it is an open inside; its
    # unseen rest is the shadow of its panels. A box's inside seen from one corner has none seen.
    lab, n = ndimage.label(~occ)
    share = ndimage.mean(seen_below, lab, np.arange(1, n + 1)) if n else np.zeros(0)
    free_lab = np.r_[False, share >= cfg.footprint_seen_share]
    if nrm is not None:
        # a region under corner_cut_gain of the footprint cannot pay for a box more (footprint_boxes)
        big = np.r_[False, np.bincount(lab.ravel(), minlength=n + 1)[1:] >= cfg.corner_cut_gain * occ.size]
        for r in np.flatnonzero(free_lab | (big & (cfg.footprint_faced_share > 0))):
            cos = _rim_cosines(lab == r, occ, uv, nrm, (hu, hv), (gu, gv))
            if free_lab[r]:
                free_lab[r] = not _behind(cos, cfg.corner_behind_cos, cfg.footprint_facing_share)
            else:
                free_lab[r] = _faced(cos, cfg.corner_behind_cos) >= cfg.footprint_faced_share
    free = free_lab[lab]
    return occ | ~free, (gu, gv)


def footprint_boxes(box: Box, p_F: np.ndarray, low: LowGrid, cfg: ObstaclesConfig,
                    n_F: np.ndarray | None = None) -> list[Box] | None:
    """The boxes of the rectangle cover of a gravity-aligned piece box's footprint (floor frame, its
    members' points in p_F), or None where the cover does not save enough."""
    hu, hv = 0.5 * box.size[:2]
    R2 = box.T[:2, :2]
    pts = p_F[box.members]
    uv = (pts[:, :2] - box.T[:2, 3]) @ R2
    inside = np.all(np.abs(uv) <= [hu + 1e-9, hv + 1e-9], axis=1)
    if inside.sum() < 3:
        return None
    nrm = None if n_F is None else (n_F[box.members[inside], :2] @ R2)
    must, (gu, gv) = footprint_grid(box, uv[inside], low, cfg, float(pts[:, 2].min()), nrm)
    free_area = (must.size - must.sum()) * gu * gv
    # what the cover can save at most: the free cells (and it must save this much, below)
    if free_area < cfg.corner_cut_gain * must.size * gu * gv or free_area * box.size[2] < cfg.corner_cut_min_m3:
        return None
    rects = rect_cover(must, cfg.footprint_max_rects)
    if rects is None:
        return None
    rects = merge_rects(rects, must.shape, cfg.footprint_max_parts, 0.0)
    if len(rects) < 2:
        return None
    cover = np.zeros(must.shape, bool)
    for r in rects:
        cover[r[0]:r[1], r[2]:r[3]] = True
    saved = (must.size - cover.sum()) * gu * gv
    if saved < cfg.corner_cut_gain * must.size * gu * gv or saved * box.size[2] < cfg.corner_cut_min_m3:
        return None
    yaw, c, height = yaw_of(box.T), box.T[:3, 3], float(box.size[2])
    iu = np.clip(np.floor((uv[:, 0] + hu) / gu).astype(int), 0, must.shape[0] - 1)
    iv = np.clip(np.floor((uv[:, 1] + hv) / gv).astype(int), 0, must.shape[1] - 1)
    taken = ~inside   # what the box had left out stays out: cover_rest gives it boxes
    out = []
    for i0, i1, j0, j1 in rects:
        mine = ~taken & (iu >= i0) & (iu < i1) & (iv >= j0) & (iv < j1)
        taken |= mine
        lo, hi = np.array([-hu + i0 * gu, -hv + j0 * gv]), np.array([-hu + i1 * gu, -hv + j1 * gv])
        mid = 0.5 * (lo + hi)
        out.append(Box(yaw_pose(yaw, c + np.r_[R2 @ mid, 0.0]), np.r_[hi - lo, height], box.kind, box.members[mine]))
    return out


_TOP_NORMAL_Z = 0.8       # a point of a top surface: its normal within ~37 deg of up
_STEP_CANDIDATES = 1      # the heights of a piece's largest inner top surfaces tried as its step (each costs a footprint cover: speed)


def step_heights(z: np.ndarray, nz: np.ndarray, lo: float, hi: float, grid: float) -> np.ndarray:
    """Heights (k,) just above the largest top surfaces inside a piece spanning lo..hi: its points'
    heights z (m,) where their normals' up part nz (m,) says they face up, binned by grid; the
    piece's own top and bottom slices are not steps."""
    top = (nz > _TOP_NORMAL_Z) & (z > lo + 2 * grid) & (z < hi - 2 * grid)
    if not top.any():
        return np.zeros(0)
    k = np.floor((z[top] - lo) / grid).astype(np.int64)
    counts = np.bincount(k)
    best = np.argsort(-counts, kind="stable")[:_STEP_CANDIDATES]
    best = best[counts[best] > 0]
    return lo + (best + 1) * grid + 0.5 * grid


def stepped_boxes(box: Box, p_F: np.ndarray, n_F: np.ndarray | None, low: LowGrid,
                  cfg: ObstaclesConfig) -> list[Box] | None:
    """A piece full up to an inner top surface and open above it (a guard's U of panels round a
    machine lower than them: the machine fills the U's footprint, so the footprint cover finds no
    free inside, and a height cut saves nothing, the panels' box above being as wide as the whole):
    the box below the step and the footprint cover of the part above it, where that saves
    corner_cut_gain of the box per box more; else None (gravity-aligned box, floor frame)."""
    if n_F is None or box.kind not in ("yaw", "small") or box.volume < cfg.corner_cut_min_m3:
        return None     # it could not save corner_cut_min_m3
    z = p_F[box.members, 2]
    lo, hi = box.z_range
    best, best_cost = None, box.volume
    per_box = cfg.corner_cut_gain * box.volume
    for zc in step_heights(z, n_F[box.members, 2], lo, hi, cfg.grid):
        above = z >= zc
        if above.sum() < 3 or (~above).sum() < 3:
            continue
        upper = Box(box.T.copy(), box.size.copy(), box.kind, box.members[above])
        upper.set_z_range(zc, hi)
        foot = footprint_boxes(upper, p_F, low, cfg, n_F)
        if foot is None:
            continue
        lower = Box(box.T.copy(), box.size.copy(), box.kind, box.members[~above])
        lower.set_z_range(lo, zc)
        parts = [lower] + foot
        cost = sum(b.volume for b in parts) + (len(parts) - 1) * per_box
        if cost < best_cost:
            best, best_cost = parts, cost
    return best
