"""Frames to clouds: confidence mask, range limits, flying-pixel filter, normals, per-point weights.

Everything works on the organised (H, W) grid with whole-array numpy/OpenCV operations; there is no
Python loop over pixels.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from scanmap.camera import CameraModel, ray_directions
from scanmap.config import CloudConfig

# 8-neighbourhood offsets (dv, du)
_NEIGHBOURS = [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)]


@dataclass
class Cloud:
    """Points of one frame in the camera frame.

    points (n, 3) float32, normals (n, 3) float32 (unit, facing the camera), weights (n,) float32
    (inverse noise variance, relative), pixels (n,) int64 flat pixel index (None in the copies the
    clouds stage keeps for fusion, which does not use them).
    """

    points: np.ndarray
    normals: np.ndarray
    weights: np.ndarray
    pixels: np.ndarray | None
    tentative: np.ndarray | None = None   # (n,) bool: passed only the relaxed flying-pixel test (fusion gates them)
    amplitude: np.ndarray | None = None   # (n,) float32: the ToF amplitude of each point's pixel, if the frame has one

    def __len__(self) -> int:
        return int(self.points.shape[0])

    def transformed(self, T_world_camera: np.ndarray) -> "Cloud":
        R = T_world_camera[:3, :3].astype(np.float32)
        t = T_world_camera[:3, 3].astype(np.float32)
        return Cloud(self.points @ R.T + t, self.normals @ R.T, self.weights, self.pixels, self.tentative,
                     self.amplitude)


def _padded(a: np.ndarray, r: int) -> np.ndarray:
    """a (H, W[, C]) padded by r NaN pixels on every side; the window offset (dv, du) of the padded
    array is then the view ``out[r + dv:r + dv + H, r + du:r + du + W]``, with no copy."""
    pad = ((r, r), (r, r)) + ((0, 0),) * (a.ndim - 2)
    return np.pad(a, pad, constant_values=np.nan)


def _neighbour_agreement(depth_m: np.ndarray, valid: np.ndarray, rel: float, abs_m: float,
                         sigma: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """(consistent, present) (H, W) int8: of a pixel's 8 neighbours, how many agree with its depth and
    how many are valid."""
    d = np.where(valid, depth_m, np.nan).astype(np.float32)
    tol = np.maximum(rel * d, np.float32(abs_m))
    if sigma is not None:
        # weak returns are noisy: two neighbours on one surface differ by ~sqrt(2) sigma
        tol = np.maximum(tol, np.float32(3.0 * np.sqrt(2.0)) * sigma)
    H, W = d.shape
    dp = _padded(d, 1)
    consistent = np.zeros(d.shape, dtype=np.int8)
    present = np.zeros(d.shape, dtype=np.int8)
    diff = np.empty_like(d)
    with np.errstate(invalid="ignore"):
        for dv, du in _NEIGHBOURS:  # 8 whole-image operations on views, not a pixel loop
            dn = dp[1 + dv:1 + dv + H, 1 + du:1 + du + W]
            np.subtract(dn, d, out=diff)
            np.abs(diff, out=diff)
            consistent += diff <= tol
            present += ~np.isnan(dn)
    return consistent, present


def flying_pixel_mask(depth_m: np.ndarray, valid: np.ndarray, rel: float, abs_m: float,
                      min_consistent, sigma: np.ndarray | None = None, min_share: float = 0.0):
    """(H, W) bool: True where a pixel agrees in depth with at least `min_consistent` of its 8 neighbours
    (min_share > 0: with that share of its valid neighbours, at least 2 and at most min_consistent).
    `min_consistent` may be a tuple of such counts: then a tuple of masks, for one pass over the image.

    Flying (mixed) pixels at depth edges sit between foreground and background and agree with
    almost none of their neighbours; a pixel on a straight edge of a real surface still agrees with 5.
    """
    consistent, present = _neighbour_agreement(depth_m, valid, rel, abs_m, sigma)

    def mask(need: int) -> np.ndarray:
        if min_share > 0:
            # weak far returns (a floor at grazing incidence) are often invalid: a pixel there has few valid
            # neighbours, and needing min_consistent of 8 would drop the whole far floor
            need = np.clip(np.ceil(min_share * present), 2, need)
        return valid & (consistent >= need)

    if isinstance(min_consistent, tuple):
        return tuple(mask(n) for n in min_consistent)
    return mask(min_consistent)


def consistent_plane_depth(P: np.ndarray, depth_m: np.ndarray, mask: np.ndarray, radius: int, rel: float,
                           abs_m: float, min_support: int = 6, at: np.ndarray | None = None) -> np.ndarray:
    """(H, W, 3): each masked pixel's point moved along its own ray onto the plane fitted to the points
    of its (2r+1)^2 window that are in `mask` and agree with its depth (|d - d_n| <= max(rel * d, abs_m)).

    ToF range noise lies along the rays, so a far floor seen at grazing incidence puts a pixel's point
    centimetres from where its ray met the floor; the plane of its neighbours on the same surface
    averages that down. A plane (1/z affine in the image) rather than the neighbours' mean, so a
    pixel at a silhouette stays on its ray instead of being pulled into the object by the one-sided
    window; the depth test keeps foreground and background apart. Pixels with fewer than min_support
    agreeing neighbours, or whose neighbours are all in one row or column, keep their own point.

    at (H, W) bool: move only these pixels (the rest of the result is P; None: every masked pixel).
    The work is done at those pixels only: their windows are gathered from the padded image as
    (k^2, n) arrays (float32), then the least-squares sums of all offsets at once as two small matrix
    products: (6, k^2) moments of the offsets times the agreement masks, (3, k^2) times the masked
    1/z differences.
    """
    at = mask if at is None else at & mask
    iv, iu = np.nonzero(at)
    if len(iv) == 0:
        return P
    H, W = mask.shape
    z = P[..., 2].astype(np.float32)
    # depth NaN where a pixel is not in the mask or not in front: such a neighbour never agrees
    d = np.where(mask & (z > 0), depth_m, np.nan).astype(np.float32)
    offsets = [(dv, du) for dv in range(-radius, radius + 1) for du in range(-radius, radius + 1)]
    Wp = W + 2 * radius
    # flat indices of each pixel's window in the padded image: (k^2, n)
    ix = np.int32 if (H + 2 * radius) * Wp < 2 ** 31 else np.int64    # half the memory of int64 indices
    win = (((iv + radius) * Wp + (iu + radius)).astype(ix)[None, :]
           + np.array([dv * Wp + du for dv, du in offsets], ix)[:, None])
    d0, z0 = d[iv, iu], z[iv, iu]
    tol = np.maximum(rel * d0, np.float32(abs_m))
    with np.errstate(invalid="ignore", divide="ignore"):
        f0 = np.float32(1.0) / z0
        ok = np.abs(_padded(d, radius).ravel()[win] - d0) <= tol     # the neighbour agrees (the pixel included)
        df = np.zeros(win.shape, np.float32)                          # its 1/z minus the pixel's, 0 where not
        np.subtract(np.float32(1.0) / _padded(z, radius).ravel()[win], f0, out=df, where=ok)
    agree = ok.astype(np.float32)
    du_, dv_ = np.array([o[1] for o in offsets], np.float32), np.array([o[0] for o in offsets], np.float32)
    # sums of the least-squares fit f - f0 = a' + b du + c dv over the agreeing neighbours
    s1, su, sv, suu, suv, svv = np.stack([np.ones_like(du_), du_, dv_, du_ * du_, du_ * dv_, dv_ * dv_]) @ agree
    sf, suf, svf = np.stack([np.ones_like(du_), du_, dv_]) @ df
    # intercept a' of the 3x3 normal equations by Cramer's rule: the moments and det are exact
    # integers in float32 (< 2^24), and the 1/z differences are small, so float32 loses nothing
    det = s1 * (suu * svv - suv * suv) - su * (su * svv - suv * sv) + sv * (su * suv - suu * sv)
    num = sf * (suu * svv - suv * suv) - su * (suf * svv - suv * svf) + sv * (suf * suv - suu * svf)
    good = (s1 >= min_support) & (det > 1e-6 * s1 ** 3)
    with np.errstate(divide="ignore", invalid="ignore"):
        a = f0 + num / det                  # the plane's 1/z at the pixel
        scale = np.where(good & (a > 0), np.float32(1.0) / (a * z0), np.float32(1.0))
    out = P.copy()
    out[iv, iu] = (P[iv, iu] * scale[:, None]).astype(P.dtype, copy=False)
    return out


def _smoothed_points(P: np.ndarray, mask: np.ndarray, radius: int) -> np.ndarray:
    """Normalised box filter of the point grid over valid pixels (noise suppression for normals)."""
    import cv2

    k = 2 * radius + 1
    m = mask.astype(P.dtype if P.dtype in (np.float32, np.float64) else np.float32)
    # three-channel copies of the mask and its sums: numpy broadcasting a 1-channel image over the 3
    # coordinates takes twice the time of these products and quotient (the same values)
    num = cv2.boxFilter(cv2.multiply(P.astype(m.dtype, copy=False), cv2.merge([m, m, m])), -1, (k, k),
                        normalize=False, borderType=cv2.BORDER_CONSTANT)
    den = cv2.boxFilter(m, -1, (k, k), normalize=False, borderType=cv2.BORDER_CONSTANT)
    with np.errstate(invalid="ignore", divide="ignore"):
        return num / cv2.merge([den, den, den])


def grid_normals(P: np.ndarray, mask: np.ndarray, step: int, smooth_radius: int,
                 at: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Normals of an organised point grid. P (H, W, 3) float32, mask (H, W) bool.

    Returns normals (H, W, 3) float32 facing the camera and ok (H, W) bool. Central differences of
    the smoothed grid where both neighbours are valid, one-sided differences where only one is.
    at (H, W) bool: only these pixels' normals (k, 3) and ok (k,), in flat order, the same values as the
    whole grid's there (the differences and products are per pixel; only the smoothing is whole-image).
    """
    S = _smoothed_points(P, mask, smooth_radius) if smooth_radius > 0 else P
    H, W = mask.shape
    # one (H, W) plane per coordinate, NaN outside the mask and in a border of `step`: the selections
    # and products below run on whole planes instead of strided (H, W, 3) views (half the time);
    # written straight into the padded planes (one pass instead of a where, a copy and a pad)
    Sp = np.full((3, H + 2 * step, W + 2 * step), np.nan, np.float32)
    Sl = Sp[:, step:step + H, step:step + W]
    for c in range(3):
        np.copyto(Sl[c], S[..., c], where=mask)
    hole = np.isnan(Sp[2])
    if at is None:
        def near(a: np.ndarray, dv: int, du: int) -> np.ndarray:   # a (..., H + 2 step, W + 2 step) at the offset
            return a[..., step + dv:step + dv + H, step + du:step + du + W]
        centre, P_at, mask_at = Sl, P, mask
    else:
        iv, iu = np.nonzero(at)

        def near(a: np.ndarray, dv: int, du: int) -> np.ndarray:
            return a[..., iv + step + dv, iu + step + du]
        centre, P_at, mask_at = Sl[:, iv, iu], P[iv, iu], mask[iv, iu]

    def diff(dv: int, du: int) -> np.ndarray:
        # the neighbour where valid, else the pixel itself: central, one-sided or (neither) zero
        return (np.where(near(hole, dv, du), centre, near(Sp, dv, du))
                - np.where(near(hole, -dv, -du), centre, near(Sp, -dv, -du)))

    a, b = diff(0, step), diff(step, 0)
    n = [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    norm = np.sqrt(dot3(n, n))
    ok = mask_at & np.isfinite(norm) & (norm > 0)
    # unit, facing the camera (n . p < 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        scale = (np.where(dot3(n, np.moveaxis(P_at, -1, 0)) > 0, -1.0, 1.0) / norm).astype(np.float32)
        return np.stack([c * scale for c in n], axis=-1), ok


def dot3(a, b) -> np.ndarray:
    """(x_a x_b + y_a y_b) + z_a z_b of two sequences of 3 coordinate planes (any shape): the values of
    np.einsum('...c,...c->...') and np.linalg.norm's sum of squares over a last axis of 3 (the same
    sums in the same order), at a sixth of the time of their reduction over a 3-long axis."""
    return (a[0] * b[0] + a[1] * b[1]) + a[2] * b[2]


@lru_cache(maxsize=16)
def _rays32(camera: CameraModel) -> np.ndarray:
    """ray_directions(camera) in float32, made once a camera (a 640 x 480 copy is ~2 ms a frame)."""
    rays = ray_directions(camera).astype(np.float32)
    rays.setflags(write=False)
    return rays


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
    P = _rays32(camera) * np.where(ok, depth_m, 0)[..., None]
    Pc = np.moveaxis(P, -1, 0)
    rng = np.sqrt(dot3(Pc, Pc))      # np.linalg.norm(P, axis=-1)
    ok &= (rng >= cfg.min_range) & (rng <= cfg.max_range)
    strict = ok
    if cfg.flying_pixel_filter:
        def sigma(k):  # range noise of a pixel from its amplitude (shot noise), or None
            if amplitude is None or k <= 0:
                return None
            return k / np.sqrt(np.maximum(np.asarray(amplitude, dtype=np.float32), 1.0))

        relaxed = tentative and cfg.tentative_min_neighbours > 0
        needs = (cfg.flying_min_neighbours,) + ((cfg.tentative_min_neighbours,) if relaxed else ())
        masks = flying_pixel_mask(depth_m, ok, cfg.flying_rel, cfg.flying_abs, needs, sigma(cfg.noise_k),
                                  cfg.flying_min_share)
        strict = masks[0]
        if relaxed:
            ok = masks[1]
        elif not (tentative and cfg.tentative_min_neighbours == 0):
            ok = strict
    else:
        ok = strict
    if cfg.smooth_radius > 0:
        far = ok & (rng >= cfg.smooth_min_range)
        P = consistent_plane_depth(P, depth_m, ok, cfg.smooth_radius, cfg.flying_rel, cfg.flying_abs, at=far)
    normals, nok = grid_normals(P, strict, cfg.normal_step, cfg.normal_smooth)
    if ok is not strict:
        # tentative pixels get normals from the relaxed grid; strict ones keep theirs (mixed pixels bend normals)
        t = ok & ~strict     # computed at these pixels only: a fifth of a TUM frame's time for the whole grid
        normals[t], nok[t] = grid_normals(P, ok, cfg.normal_step, cfg.normal_smooth, at=t)
    keep = ok & nok
    idx = np.flatnonzero(keep)
    p = P.reshape(-1, 3)[idx]
    n = normals.reshape(-1, 3)[idx]
    r = rng.reshape(-1)[idx]
    # noise grows with range (sigma ~ range) and at grazing incidence: weight = cos / range^2
    cos = np.abs(dot3(n.T, p.T)) / np.maximum(r, 1e-6)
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
    return Cloud(np.compress(keep_angle, p, axis=0).astype(np.float32, copy=False), np.compress(keep_angle, n, axis=0),
                 w[keep_angle].astype(np.float32),
                 idx.astype(np.int64), tent, amp)
