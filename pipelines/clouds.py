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
    tentative: np.ndarray | None = None   # (n,) bool: passed only the relaxed flying-pixel test (fusion gates them)
    amplitude: np.ndarray | None = None   # (n,) float32: the ToF amplitude of each point's pixel, if the frame has one

    def __len__(self) -> int:
        return int(self.points.shape[0])

    def transformed(self, T_world_camera: np.ndarray) -> "Cloud":
        R = T_world_camera[:3, :3].astype(np.float32)
        t = T_world_camera[:3, 3].astype(np.float32)
        return Cloud(self.points @ R.T + t, self.normals @ R.T, self.weights, self.pixels, self.tentative,
                     self.amplitude)


def _shift(a: np.ndarray, dv: int, du: int, fill) -> np.ndarray:
    """a shifted so that out[v, u] = a[v + dv, u + du] (fill outside)."""
    out = np.full_like(a, fill)
    H, W = a.shape[:2]
    vs, vd = (slice(dv, H), slice(0, H - dv)) if dv >= 0 else (slice(0, H + dv), slice(-dv, H))
    us, ud = (slice(du, W), slice(0, W - du)) if du >= 0 else (slice(0, W + du), slice(-du, W))
    out[vd, ud] = a[vs, us]
    return out


def flying_pixel_mask(depth_m: np.ndarray, valid: np.ndarray, rel: float, abs_m: float,
                      min_consistent: int, sigma: np.ndarray | None = None, min_share: float = 0.0) -> np.ndarray:
    """(H, W) bool: True where a pixel agrees in depth with at least `min_consistent` of its 8 neighbours
    (min_share > 0: with that share of its valid neighbours, at least 2 and at most min_consistent).

    Flying (mixed) pixels at depth edges sit between foreground and background and agree with
    almost none of their neighbours; a pixel on a straight edge of a real surface still agrees with 5.
    """
    d = np.where(valid, depth_m, np.nan).astype(np.float32)
    tol = np.maximum(rel * d, abs_m)
    if sigma is not None:
        # weak returns are noisy: two neighbours on one surface differ by ~sqrt(2) sigma
        tol = np.maximum(tol, 3.0 * np.sqrt(2.0) * sigma)
    consistent = np.zeros(d.shape, dtype=np.int8)
    present = np.zeros(d.shape, dtype=np.int8)
    with np.errstate(invalid="ignore"):
        for dv, du in _NEIGHBOURS:  # 8 whole-image operations, not a pixel loop
            dn = _shift(d, dv, du, np.nan)
            consistent += np.abs(dn - d) <= tol
            present += np.isfinite(dn)
    if min_share > 0:
        # weak far returns (a floor at grazing incidence) are often invalid: a pixel there has few valid
        # neighbours, and needing min_consistent of 8 would drop the whole far floor
        need = np.clip(np.ceil(min_share * present), 2, min_consistent)
        return valid & (consistent >= need)
    return valid & (consistent >= min_consistent)


def consistent_plane_depth(P: np.ndarray, depth_m: np.ndarray, mask: np.ndarray, radius: int, rel: float,
                           abs_m: float, min_support: int = 6) -> np.ndarray:
    """(H, W, 3): each masked pixel's point moved along its own ray onto the plane fitted to the points
    of its (2r+1)^2 window that are in `mask` and agree with its depth (|d - d_n| <= max(rel * d, abs_m)).

    ToF range noise lies along the rays, so a far floor seen at grazing incidence puts a pixel's point
    centimetres from where its ray met the floor; the plane of its neighbours on the same surface
    averages that down. A plane (1/z affine in the image) rather than the neighbours' mean, so a
    pixel at a silhouette stays on its ray instead of being pulled into the object by the one-sided
    window; the depth test keeps foreground and background apart. Pixels with fewer than min_support
    agreeing neighbours, or whose neighbours are all in one row or column, keep their own point.
    Whole-image shifts, one per window offset: no loop over pixels.
    """
    z = P[..., 2].astype(np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        f = np.where(mask & (z > 0), 1.0 / z, np.nan)
    d = np.where(mask, depth_m, np.nan).astype(np.float32)
    tol = np.maximum(rel * d, abs_m)
    # sums of the least-squares fit f = a + b du + c dv over the agreeing neighbours (the pixel included)
    s1 = np.where(np.isfinite(f), 1.0, 0.0)
    su = np.zeros_like(s1); sv = np.zeros_like(s1)
    suu = np.zeros_like(s1); suv = np.zeros_like(s1); svv = np.zeros_like(s1)
    sf = np.nan_to_num(f); suf = np.zeros_like(s1); svf = np.zeros_like(s1)
    with np.errstate(invalid="ignore"):
        for dv in range(-radius, radius + 1):
            for du in range(-radius, radius + 1):
                if dv == 0 and du == 0:
                    continue
                fn = _shift(f, dv, du, np.nan)
                ok = (np.abs(_shift(d, dv, du, np.nan) - d) <= tol) & np.isfinite(fn)
                w = ok.astype(np.float64)
                fw = np.where(ok, fn, 0.0)
                s1 += w; su += du * w; sv += dv * w
                suu += du * du * w; suv += du * dv * w; svv += dv * dv * w
                sf += fw; suf += du * fw; svf += dv * fw
    # intercept a of the 3x3 normal equations by Cramer's rule
    det = s1 * (suu * svv - suv * suv) - su * (su * svv - suv * sv) + sv * (su * suv - suu * sv)
    num = sf * (suu * svv - suv * suv) - su * (suf * svv - suv * svf) + sv * (suf * suv - suu * svf)
    good = mask & (s1 >= min_support) & (det > 1e-6 * s1 ** 3)
    with np.errstate(divide="ignore", invalid="ignore"):
        a = num / det
        scale = np.where(good & (a > 0), 1.0 / (a * z), 1.0)
    return (P * scale[..., None]).astype(P.dtype)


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
                   valid: np.ndarray | None = None, amplitude: np.ndarray | None = None,
                   tentative: bool = False) -> Cloud:
    """One depth frame (H, W) metres (0 / non-finite = invalid) -> Cloud in the camera frame.

    `valid` (H, W) bool is the frame's confidence mask (Frame.valid); None = depth > 0.
    `tentative`: also return the points that fail the flying-pixel test but pass a relaxed one
    (cfg.tentative_min_neighbours), flagged in Cloud.tentative. A far floor seen at grazing incidence
    changes depth by centimetres per pixel and fails the strict test although it is real; fusion keeps
    such points only where several frames agree and they lie on the local surface.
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
    strict = ok
    if cfg.flying_pixel_filter:
        def sigma(k):  # range noise of a pixel from its amplitude (shot noise), or None
            if amplitude is None or k <= 0:
                return None
            return k / np.sqrt(np.maximum(np.asarray(amplitude, dtype=np.float32), 1.0))

        strict = flying_pixel_mask(depth_m, ok, cfg.flying_rel, cfg.flying_abs, cfg.flying_min_neighbours,
                                   sigma(cfg.noise_k), cfg.flying_min_share)
        if tentative and cfg.tentative_min_neighbours >= 0:
            if cfg.tentative_min_neighbours > 0:
                ok = flying_pixel_mask(depth_m, ok, cfg.flying_rel, cfg.flying_abs, cfg.tentative_min_neighbours,
                                       sigma(cfg.noise_k), cfg.flying_min_share)
        else:
            ok = strict
    else:
        ok = strict
    if cfg.smooth_radius > 0:
        far = ok & (rng >= cfg.smooth_min_range)
        if far.any():
            P = np.where(far[..., None], consistent_plane_depth(P, depth_m, ok, cfg.smooth_radius, cfg.flying_rel,
                                                                cfg.flying_abs), P)
    normals, nok = grid_normals(P, strict, cfg.normal_step, cfg.normal_smooth)
    if ok is not strict:
        # tentative pixels get normals from the relaxed grid; strict ones keep theirs (mixed pixels bend normals)
        n2, nok2 = grid_normals(P, ok, cfg.normal_step, cfg.normal_smooth)
        t = ok & ~strict
        normals[t], nok = n2[t], np.where(t, nok2, nok)
    keep = ok & nok
    idx = np.flatnonzero(keep)
    p = P.reshape(-1, 3)[idx]
    n = normals.reshape(-1, 3)[idx]
    r = rng.reshape(-1)[idx]
    # noise grows with range (sigma ~ range) and at grazing incidence: weight = cos / range^2
    cos = np.abs(np.einsum("ij,ij->i", n, p)) / np.maximum(r, 1e-6)
    w = np.clip(cos, cfg.min_incidence_cos, 1.0) / np.maximum(r, 0.1) ** 2
    keep_angle = cos >= cfg.min_incidence_cos
    tent = None
    if ok is not strict:
        t = ~strict.reshape(-1)[idx]
        # mixed pixels form veils along the viewing rays (normal across the ray): not tentative points
        keep_angle &= ~t | (cos >= cfg.tentative_min_incidence_cos)
        tent = t[keep_angle]
    idx = idx[keep_angle]
    amp = None if amplitude is None else np.asarray(amplitude).reshape(-1)[idx].astype(np.float32)
    return Cloud(p[keep_angle].astype(np.float32), n[keep_angle], w[keep_angle].astype(np.float32),
                 idx.astype(np.int64), tent, amp)
