"""Frames to clouds: confidence mask, range limits, flying-pixel filter, normals, per-point weights.

Everything works on the organised (H, W) grid with whole-array numpy/OpenCV operations; there is no
Python loop over pixels.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scanmap.camera import CameraModel, ray_directions
from scanmap.config import CloudConfig

# 8-neighbourhood offsets (dv, du)
_NEIGHBOURS = [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)]


@dataclass
class Cloud:
    """Points of one frame in the camera frame.

    points (n, 3) float32, normals (n, 3) float32 (unit, facing the camera), weights (n,) float32
    (inverse noise variance, relative), pixels (n,) int64 flat pixel index.
    """

    points: np.ndarray
    normals: np.ndarray
    weights: np.ndarray
    pixels: np.ndarray

    def __len__(self) -> int:
        return int(self.points.shape[0])

    def transformed(self, T_world_camera: np.ndarray) -> "Cloud":
        R = T_world_camera[:3, :3].astype(np.float32)
        t = T_world_camera[:3, 3].astype(np.float32)
        return Cloud(self.points @ R.T + t, self.normals @ R.T, self.weights, self.pixels)


def _shift(a: np.ndarray, dv: int, du: int, fill) -> np.ndarray:
    """a shifted so that out[v, u] = a[v + dv, u + du] (fill outside)."""
    out = np.full_like(a, fill)
    H, W = a.shape[:2]
    vs, vd = (slice(dv, H), slice(0, H - dv)) if dv >= 0 else (slice(0, H + dv), slice(-dv, H))
    us, ud = (slice(du, W), slice(0, W - du)) if du >= 0 else (slice(0, W + du), slice(-du, W))
    out[vd, ud] = a[vs, us]
    return out


def flying_pixel_mask(depth_m: np.ndarray, valid: np.ndarray, rel: float, abs_m: float,
                      min_consistent: int, sigma: np.ndarray | None = None) -> np.ndarray:
    """(H, W) bool: True where a pixel agrees in depth with at least `min_consistent` of its 8 neighbours.

    Flying (mixed) pixels at depth edges sit between foreground and background and agree with
    almost none of their neighbours; a pixel on a straight edge of a real surface still agrees with 5.
    """
    d = np.where(valid, depth_m, np.nan).astype(np.float32)
    tol = np.maximum(rel * d, abs_m)
    if sigma is not None:
        # weak returns are noisy: two neighbours on one surface differ by ~sqrt(2) sigma
        tol = np.maximum(tol, 3.0 * np.sqrt(2.0) * sigma)
    consistent = np.zeros(d.shape, dtype=np.int8)
    with np.errstate(invalid="ignore"):
        for dv, du in _NEIGHBOURS:  # 8 whole-image operations, not a pixel loop
            consistent += np.abs(_shift(d, dv, du, np.nan) - d) <= tol
    return valid & (consistent >= min_consistent)


def _smoothed_points(P: np.ndarray, mask: np.ndarray, radius: int) -> np.ndarray:
    """Normalised box filter of the point grid over valid pixels (noise suppression for normals)."""
    import cv2

    k = 2 * radius + 1
    m = mask.astype(np.float32)
    num = cv2.boxFilter(P * m[..., None], -1, (k, k), normalize=False, borderType=cv2.BORDER_CONSTANT)
    den = cv2.boxFilter(m, -1, (k, k), normalize=False, borderType=cv2.BORDER_CONSTANT)
    with np.errstate(invalid="ignore", divide="ignore"):
        return num / den[..., None]


def grid_normals(P: np.ndarray, mask: np.ndarray, step: int, smooth_radius: int) -> tuple[np.ndarray, np.ndarray]:
    """Normals of an organised point grid. P (H, W, 3) float32, mask (H, W) bool.

    Returns normals (H, W, 3) float32 facing the camera and ok (H, W) bool. Central differences of
    the smoothed grid where both neighbours are valid, one-sided differences where only one is.
    """
    S = _smoothed_points(P, mask, smooth_radius) if smooth_radius > 0 else P
    S = np.where(mask[..., None], S, np.nan)

    def diff(dv, du):
        fwd, bwd = _shift(S, dv, du, np.nan), _shift(S, -dv, -du, np.nan)
        central, f1, b1 = fwd - bwd, fwd - S, S - bwd
        d = np.where(np.isfinite(central[..., :1]), central, np.where(np.isfinite(f1[..., :1]), f1, b1))
        return d

    du_vec = diff(0, step)
    dv_vec = diff(step, 0)
    n = np.cross(du_vec, dv_vec)
    norm = np.linalg.norm(n, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        n = n / norm[..., None]
    ok = mask & np.isfinite(norm) & (norm > 0)
    # face the camera: n . p < 0
    flip = np.einsum("hwc,hwc->hw", np.nan_to_num(n), P) > 0
    n[flip] *= -1
    return n.astype(np.float32), ok


def frame_to_cloud(depth_m: np.ndarray, camera: CameraModel, cfg: CloudConfig,
                   valid: np.ndarray | None = None, amplitude: np.ndarray | None = None) -> Cloud:
    """One depth frame (H, W) metres (0 / non-finite = invalid) -> Cloud in the camera frame.

    `valid` (H, W) bool is the frame's confidence mask (Frame.valid); None = depth > 0.
    """
    depth_m = np.asarray(depth_m, dtype=np.float32)
    if depth_m.shape != (camera.height, camera.width):
        from scanmap.errors import ScanmapError

        raise ScanmapError(f"depth frame shape {depth_m.shape} does not match camera {camera.height}x{camera.width}")
    ok = np.isfinite(depth_m) & (depth_m > 0)
    if valid is not None:
        ok &= np.asarray(valid, dtype=bool)
    rays = ray_directions(camera).astype(np.float32)
    P = rays * np.where(ok, depth_m, 0)[..., None]
    rng = np.linalg.norm(P, axis=-1)
    ok &= (rng >= cfg.min_range) & (rng <= cfg.max_range)
    if cfg.flying_pixel_filter:
        sigma = None
        if amplitude is not None and cfg.noise_k > 0:
            sigma = cfg.noise_k / np.sqrt(np.maximum(np.asarray(amplitude, dtype=np.float32), 1.0))
        ok = flying_pixel_mask(depth_m, ok, cfg.flying_rel, cfg.flying_abs, cfg.flying_min_neighbours, sigma)
    normals, nok = grid_normals(P, ok, cfg.normal_step, cfg.normal_smooth)
    keep = ok & nok
    idx = np.flatnonzero(keep)
    p = P.reshape(-1, 3)[idx]
    n = normals.reshape(-1, 3)[idx]
    r = rng.reshape(-1)[idx]
    # noise grows with range (sigma ~ range) and at grazing incidence: weight = cos / range^2
    cos = np.abs(np.einsum("ij,ij->i", n, p)) / np.maximum(r, 1e-6)
    w = np.clip(cos, cfg.min_incidence_cos, 1.0) / np.maximum(r, 0.1) ** 2
    keep_angle = cos >= cfg.min_incidence_cos
    return Cloud(p[keep_angle].astype(np.float32), n[keep_angle], w[keep_angle].astype(np.float32),
                 idx[keep_angle].astype(np.int64))
