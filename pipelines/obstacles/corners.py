"""Empty corners cut off a piece's box: a round or chamfered object becomes a cross of two boxes.

A box round a pedestal of radius r holds four corners of free space (each reaching r (sqrt 2 - 1) past
the surface), the largest part of the box volume far from any obstacle on the simulated cells. The
cross of two gravity-aligned boxes with the piece's yaw, [u0, u1] x [-hv, hv] and [-hu, hu] x [v0, v1]
in the box frame, leaves the four corners out. A corner is cut only where
- no point of the piece lies in it but a few strays (corner_strays; they get cover boxes), and
- it is not behind the surface next to it: map normals point to the camera that saw them, and an L of
  two faces of a box seen from one corner has its inside corner behind both (the box's unseen part:
  it stays in). A corner beside a pedestal's unseen side is not behind anything the cameras saw: it is
  cut like the others (a box around the seen points does not hold the unseen side either).
"""
from __future__ import annotations

import numpy as np

from scanmap.config import ObstaclesConfig

from .boxes import Box, yaw_of, yaw_pose


def best_cross(uv: np.ndarray, hu: float, hv: float, grid: float, strays: int = 0):
    """The cross of least footprint area that holds points uv (n, 2) (box frame, inside [-hu, hu] x
    [-hv, hv]) but at most 2 `strays` of them: (u0, u1, v0, v1, area) or None. Points with u outside
    [u0, u1] must lie in [v0, v1]; u0 = -hu or u1 = hu keeps that side's corners (a T, for a piece
    whose far side was not seen). Cuts lie on the cell edges of an occupancy grid of about `grid`
    over the box, so every candidate costs a few sums of cell counts, not a pass over the points."""
    nu, nv = max(1, int(np.ceil(2 * hu / grid))), max(1, int(np.ceil(2 * hv / grid)))
    H, _, _ = np.histogram2d(uv[:, 0], uv[:, 1], bins=[nu, nv], range=[[-hu, hu], [-hv, hv]])
    P = np.r_[np.zeros((1, nv)), np.cumsum(H, axis=0)]                    # (nu + 1, nv): columns left of i
    i0, i1 = np.arange(0, nu // 2 + 1), np.arange((nu + 1) // 2, nu + 1)
    out = P[i0][:, None, :] + (P[nu] - P[i1])[None, :, :]                 # (n0, n1, nv): counts outside the band
    below = np.cumsum(out, axis=2)
    above = np.cumsum(out[:, :, ::-1], axis=2)[:, :, ::-1]
    j0 = np.argmax(below > strays, axis=2)                                # first row holding more than strays below it
    j1 = nv - 1 - np.argmax((above > strays)[:, :, ::-1], axis=2)
    gu, gv = 2 * hu / nu, 2 * hv / nv
    u0, u1 = -hu + i0 * gu, -hu + i1 * gu
    v0, v1 = -hv + j0 * gv, -hv + (j1 + 1) * gv
    w = (u1[None, :] - u0[:, None])
    h = v1 - v0
    area = w * 2 * hv + 2 * hu * h - w * h
    ok = (below[:, :, -1] > 2 * strays) & (h >= grid) & (w >= grid)
    if not ok.any():
        return None
    area = np.where(ok, area, np.inf)
    a, b = np.unravel_index(int(np.argmin(area)), area.shape)
    return float(u0[a]), float(u1[b]), float(v0[a, b]), float(v1[a, b]), float(area[a, b])


def _behind_surface(uv: np.ndarray, n_uv: np.ndarray, lo: np.ndarray, hi: np.ndarray, reach: float,
                    behind_cos: float) -> bool:
    """Whether the corner [lo, hi] (2,) x (2,) (box frame) lies behind the surface next to it: the
    side-facing points within `reach` of it (uv (n, 2), horizontal normals n_uv (n, 2)) face away
    from its centre, the median cosine below -behind_cos."""
    gap = np.maximum(np.maximum(lo - uv, uv - hi), 0.0)
    near = np.hypot(gap[:, 0], gap[:, 1]) <= reach
    if near.sum() < 5:
        return False
    d = 0.5 * (lo + hi) - uv[near]
    cos = np.einsum("ij,ij->i", n_uv[near], d) / np.maximum(
        np.linalg.norm(n_uv[near], axis=1) * np.linalg.norm(d, axis=1), 1e-9)
    return bool(np.median(cos) < -behind_cos)


def cross_boxes(box: Box, p_F: np.ndarray, n_F: np.ndarray, cfg: ObstaclesConfig) -> list[Box] | None:
    """The two boxes of the cross that cuts the four free corners of `box` (gravity-aligned, floor
    frame, its members' points p_F and normals n_F), or None where that does not save enough."""
    hu, hv = 0.5 * box.size[:2]
    R2 = box.T[:2, :2]
    pts, nrm = p_F[box.members], n_F[box.members]
    uv = (pts[:, :2] - box.T[:2, 3]) @ R2
    inside = np.all(np.abs(uv) <= [hu + 1e-9, hv + 1e-9], axis=1)
    cross = best_cross(uv[inside], hu, hv, cfg.grid, int(cfg.corner_strays * len(uv)))
    if cross is None:
        return None
    u0, u1, v0, v1, area = cross
    height = float(box.size[2])
    if area > (1 - cfg.corner_cut_gain) * 4 * hu * hv or (4 * hu * hv - area) * height < cfg.corner_cut_min_m3:
        return None
    side = np.abs(nrm[:, 2]) < 0.7
    n_uv = nrm[side, :2] @ R2
    reach = max(2 * cfg.grid, 0.25 * min(hu, hv))
    for lo_u, hi_u in ((-hu, u0), (u1, hu)):
        for lo_v, hi_v in ((-hv, v0), (v1, hv)):
            lo, hi = np.array([lo_u, lo_v]), np.array([hi_u, hi_v])
            if np.all(hi - lo > 1e-9) and _behind_surface(uv[side], n_uv, lo, hi, reach, cfg.corner_behind_cos):
                return None
    yaw, c = yaw_of(box.T), box.T[:3, 3]
    # the strays left in the corners (and any point the piece's box had left out) are no member:
    # cover_rest gives them boxes of their own
    in_a = (uv[:, 0] >= u0) & (uv[:, 0] <= u1) & inside
    in_b = ~in_a & (uv[:, 1] >= v0) & (uv[:, 1] <= v1) & inside
    a = Box(yaw_pose(yaw, c + np.r_[R2 @ [0.5 * (u0 + u1), 0.0], 0.0]), np.array([u1 - u0, 2 * hv, height]),
            box.kind, box.members[in_a])
    b = Box(yaw_pose(yaw, c + np.r_[R2 @ [0.0, 0.5 * (v0 + v1)], 0.0]), np.array([2 * hu, v1 - v0, height]),
            box.kind, box.members[in_b])
    return [a, b]


def footprint_area(parts: list[Box], box: Box, grid: float) -> float:
    """Area (m2) of the union of the footprints of `parts` (boxes of the yaw of `box`, inside its
    footprint), on a lattice of half `grid` cells over box's footprint."""
    hu, hv = 0.5 * box.size[:2]
    nu, nv = max(1, int(np.ceil(4 * hu / grid))), max(1, int(np.ceil(4 * hv / grid)))
    u, v = np.meshgrid(-hu + (np.arange(nu) + 0.5) * 2 * hu / nu, -hv + (np.arange(nv) + 0.5) * 2 * hv / nv, indexing="ij")
    xy = np.c_[u.ravel(), v.ravel()] @ box.T[:2, :2].T + box.T[:2, 3]
    inside = np.zeros(len(xy), bool)
    for p in parts:
        q = (xy - p.T[:2, 3]) @ p.T[:2, :2]
        inside |= np.all(np.abs(q) <= 0.5 * p.size[:2] + 1e-9, axis=1)
    return float(inside.sum()) * 4 * hu * hv / (nu * nv)


def cut_corners(boxes: list[Box], p_F: np.ndarray, n_F: np.ndarray | None, cfg: ObstaclesConfig,
                low=None) -> list[Box]:
    """Every gravity-aligned piece box whose corners are free replaced by its cross, or else (low: a
    footprint.LowGrid of what the cameras saw) by the rectangle cover of its footprint, where that
    leaves an L's or a U's open inside free (boxes in the floor frame before the margin; p_F (n, 3)
    and n_F (n, 3) the map points and normals in the floor frame)."""
    from .footprint import footprint_boxes, stepped_boxes

    cross_on = n_F is not None and cfg.corner_cut_gain > 0
    foot_on = low is not None and cfg.footprint_max_parts > 1 and cfg.corner_cut_gain > 0
    if not (cross_on or foot_on):
        return boxes
    out: list[Box] = []
    for b in boxes:
        cut = None
        if b.kind in ("yaw", "small") and len(b.members) >= cfg.corner_cut_min_points:
            cut = cross_boxes(b, p_F, n_F, cfg) if cross_on else None
            foot = footprint_boxes(b, p_F, low, cfg, n_F) if foot_on else None
            if foot is not None:
                # each box more costs the budget a merge: it must save corner_cut_gain of the footprint
                base = cut if cut is not None else [b]
                per_box = cfg.corner_cut_gain * float(np.prod(b.size[:2]))
                if footprint_area(foot, b, cfg.grid) + (len(foot) - len(base)) * per_box < footprint_area(base, b, cfg.grid):
                    cut = foot
            step = stepped_boxes(b, p_F, n_F, low, cfg) if foot_on else None
            if step is not None:
                base = cut if cut is not None else [b]
                per_box = cfg.corner_cut_gain * b.volume
                if sum(p.volume for p in step) + (len(step) - len(base)) * per_box < sum(p.volume for p in base):
                    cut = step
        out += cut if cut is not None else [b]
    return out
