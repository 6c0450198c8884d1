"""Synthetic views of textured planes with known poses, for tests and benchmarks of this stage.

Not a simulator of the ToF camera (that lives in devices/simulator); just exact geometry: each
pixel's ray hits the nearest plane, whose texture gives the amplitude and whose distance the depth.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class TexturedPlane:
    """Plane through origin (3,) spanned by unit axes u, v (3,); texture (h,w) float sampled at
    texel_m metres per texel, centred on origin."""
    origin: np.ndarray
    u: np.ndarray
    v: np.ndarray
    texture: np.ndarray
    texel_m: float = 0.004


def make_texture(size: int = 512, seed: int = 0) -> np.ndarray:
    """(size,size) float32 in [0,1]: band-limited noise plus blobs and edges, rich in SIFT features."""
    import cv2
    rng = np.random.default_rng(seed)
    img = np.zeros((size, size), np.float32)
    for s, w in ((4, 0.2), (16, 0.4), (48, 0.4)):
        n = rng.random((size // s + 2, size // s + 2)).astype(np.float32)
        img += w * cv2.resize(n, (size, size), interpolation=cv2.INTER_CUBIC)
    for _ in range(size // 8):
        c = tuple(int(x) for x in rng.integers(0, size, 2))
        r = int(rng.integers(3, size // 20))
        cv2.circle(img, c, r, float(rng.random() * 1.5), -1)
    for _ in range(size // 16):
        p = rng.integers(0, size, 4)
        cv2.rectangle(img, (int(p[0]), int(p[1])), (int(p[0]) + 12, int(p[1]) + 20), float(rng.random() * 1.5), -1)
    img = cv2.GaussianBlur(img, (0, 0), 1.0)
    img -= img.min()
    return img / max(float(img.max()), 1e-6)


def render(planes: list[TexturedPlane], T_world_camera: np.ndarray, K: np.ndarray, width: int, height: int,
           *, amp_scale: float = 3000.0, noise_amp: float = 0.0, noise_depth_rel: float = 0.0,
           rng: np.random.Generator | None = None, exposure: float = 1.0,
           falloff: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Render amplitude (H,W) uint16 and radial depth (H,W) float32 metres (0 = no surface).

    exposure multiplies the amplitude (a camera changing its exposure); falloff makes it fall with
    the square of the range (amp_scale at 1 m), as a ToF camera's own illumination does."""
    import cv2
    rng = np.random.default_rng(0) if rng is None else rng
    uu, vv = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    ray_c = np.stack([(uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], np.ones_like(uu)], -1)
    ray_c /= np.linalg.norm(ray_c, axis=-1, keepdims=True)
    R, c = T_world_camera[:3, :3], T_world_camera[:3, 3]
    ray_w = ray_c @ R.T
    best = np.full((height, width), np.inf)
    amp = np.zeros((height, width), np.float32)
    for p in planes:
        nrm = np.cross(p.u, p.v)
        denom = ray_w @ nrm
        with np.errstate(divide="ignore", invalid="ignore"):
            s = ((p.origin - c) @ nrm) / denom
        hit = c + ray_w * s[..., None]
        a = (hit - p.origin) @ p.u / p.texel_m + p.texture.shape[1] / 2.0
        b = (hit - p.origin) @ p.v / p.texel_m + p.texture.shape[0] / 2.0
        inside = (s > 0.05) & (a >= 0) & (a < p.texture.shape[1] - 1) & (b >= 0) & (b < p.texture.shape[0] - 1)
        closer = inside & (s < best)
        if not closer.any():
            continue
        val = cv2.remap(p.texture, a.astype(np.float32), b.astype(np.float32), cv2.INTER_LINEAR)
        amp = np.where(closer, val, amp)
        best = np.where(closer, s, best)
    depth = np.where(np.isfinite(best), best, 0.0)
    a16 = (0.1 + amp) * amp_scale * exposure
    if falloff:
        a16 = a16 / np.maximum(depth, 0.05) ** 2
    if noise_amp > 0:
        a16 = a16 + rng.normal(0, noise_amp, a16.shape)
    if noise_depth_rel > 0:
        depth = depth * (1 + rng.normal(0, noise_depth_rel, depth.shape))
    a16 = np.where(depth > 0, a16, 0)
    return np.clip(a16, 0, 65535).astype(np.uint16), depth.astype(np.float32)


def look_at(eye: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """T_world_camera (4,4) of an optical-frame camera (x right, y down, z forward) at eye looking at target."""
    z = np.asarray(target, float) - np.asarray(eye, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, float))
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = eye
    return T


def box_corner_scene(seed: int = 0) -> list[TexturedPlane]:
    """A wall at y = 2 m, a floor at z = 0 and a side wall at x = 1.2 m: a non-planar cell corner."""
    e = np.eye(3)
    return [
        TexturedPlane(np.array([0.0, 2.0, 1.0]), e[0], -e[2], make_texture(768, seed), 0.005),
        TexturedPlane(np.array([0.0, 1.0, 0.0]), e[0], e[1], make_texture(768, seed + 1), 0.005),
        TexturedPlane(np.array([1.2, 1.0, 1.0]), e[1], -e[2], make_texture(512, seed + 2), 0.005),
    ]


def sweep_poses(n: int, *, eye=(0.3, 0.2, 0.9), target=(0.3, 2.0, 0.7), pan_m: float = 0.6,
                tilt_m: float = 0.15, shift_m: float = 0.06) -> np.ndarray:
    """(n,4,4) T_world_camera of a camera panning across the box corner scene (look-at target moves
    by pan_m sideways, small sideways translation shift_m and a slight tilt)."""
    out = []
    for k in range(n):
        s = k / max(n - 1, 1) - 0.5
        e = np.asarray(eye, float) + [shift_m * s, 0.0, 0.02 * np.sin(3 * s)]
        tg = np.asarray(target, float) + [pan_m * s, 0.0, tilt_m * np.sin(2 * np.pi * s)]
        out.append(look_at(e, tg))
    return np.array(out)


def write_synthetic_session(path, T_world_camera: np.ndarray, *, width: int = 224, height: int = 172,
                            f: float = 200.0, seed: int = 0, noise_depth_rel: float = 0.005,
                            jump_from: int | None = None, jump_m=(0.0, 0.0, 0.0), dt: float = 0.1,
                            exposures=None, falloff: bool = False):
    """Render a session of the box corner scene with SessionWriter; tracker = camera (identity
    hand-eye). Tracker poses from frame jump_from on are shifted by jump_m (a Lighthouse jump).
    exposures: (n,) amplitude factor per frame or None; falloff: amplitude ~ 1/range^2 (see render).
    Returns the CameraModel."""
    from scanmap.camera import CameraModel
    from scanmap.session import SessionWriter
    cam = CameraModel(width, height, f, f, width / 2.0, height / 2.0, depth="radial", depth_scale=0.001)
    scene = box_corner_scene(seed)
    rng = np.random.default_rng(seed)
    with SessionWriter(path, cam) as w:
        for k, T in enumerate(T_world_camera):
            amp, depth = render(scene, T, cam.K, width, height, noise_amp=15.0, noise_depth_rel=noise_depth_rel, rng=rng,
                                exposure=1.0 if exposures is None else float(exposures[k]), falloff=falloff)
            t = k * dt
            w.add_frame(t, np.round(depth * 1000).astype(np.uint16), amp, None)
            Tp = T.copy()
            if jump_from is not None and k >= jump_from:
                Tp[:3, 3] += np.asarray(jump_m, float)
            w.add_pose(t, Tp, True)
    return cam
