"""The margin every box is grown by: half a voxel + the registration error + extra + a pixel's
footprint at the range its points were seen from; boxes that stand on the floor reach down to it."""
from __future__ import annotations

import numpy as np

from scanmap.config import ObstaclesConfig

from .boxes import Box


def edge_footprints(p_F: np.ndarray, cams_F: np.ndarray | None, pixel_angle: float, cfg: ObstaclesConfig):
    """(footprint (n,) m, unit ray (n, 3)) of each point seen from its nearest camera, or None."""
    if cams_F is None or not len(cams_F) or pixel_angle <= 0 or cfg.edge_pixels <= 0:
        return None
    from scipy.spatial import cKDTree

    rng, j = cKDTree(cams_F).query(p_F)
    ray = (p_F - cams_F[j]) / np.maximum(rng, 1e-9)[:, None]
    return rng * cfg.edge_pixels * pixel_angle, ray


def box_margin(box: Box, margin: float, foot, n_F: np.ndarray | None, cfg: ObstaclesConfig) -> np.ndarray:
    """(3,) margin per box axis: `margin` + the footprint of the silhouette pixel the flying-pixel
    filter took (the surface reaches that far beyond the map's last points: 8 mm at 4 m)."""
    margin_v = np.full(3, margin)
    members = box.members
    if foot is None or not len(members):
        return margin_v
    base, ray = foot[0][members], foot[1][members]
    along = np.ones((len(members), 3))
    if n_F is not None:
        # on a surface seen obliquely (a table top from 3 m) a pixel is stretched by 1 / cos
        # along the ray's direction in the surface: the rim is lost farther out that way
        nn = n_F[members]
        dot = np.einsum("ij,ij->i", ray, nn)
        t = ray - dot[:, None] * nn
        t /= np.maximum(np.linalg.norm(t, axis=1), 1e-9)[:, None]
        along = np.maximum(1.0, np.abs(t @ box.T[:3, :3]) / np.maximum(np.abs(dot), cfg.edge_min_cos)[:, None])
    return margin_v + np.percentile(base[:, None] * along, cfg.edge_percentile, axis=0)


def inflate(box: Box, margin_v: np.ndarray, clearance: float, cfg: ObstaclesConfig) -> Box:
    """The box grown by margin_v (3,) per axis; one that stands on the floor (its bottom within the
    floor's clearance, m) extends down to it."""
    out = Box(box.T.copy(), np.maximum(box.size, cfg.min_box_size) + 2 * margin_v, box.kind, box.members)
    if out.kind != "oriented":
        lo, hi = out.z_range
        if lo < clearance + margin_v[2] + cfg.grid:
            out.set_z_range(0.0, hi)   # the points close to the floor were taken as floor
    return out
