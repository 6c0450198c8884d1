"""An ifm O3D301-like ToF camera, ray-cast with Open3D's RaycastingScene (open3d.t.geometry).

Per pixel: radial distance along the ray (the native ToF quantity), amplitude from reflectivity,
incidence and range (1/r^2), Gaussian range noise growing with range and with weaker returns
(sigma ~ 1/sqrt(amplitude), i.e. ~ r / sqrt(reflectivity * cos)), flying pixels at depth edges
(amplitude-weighted mixture of the two depths, as a ToF pixel straddling an edge measures), and invalid
pixels (confidence bit 0 set, depth 0) at grazing incidence, low amplitude, saturation, no return and
beyond range. An exposure factor per frame scales the amplitude (and so the noise), as a real camera's
changing exposure time does. All vectorised over the image.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from scanmap.camera import CameraModel, ray_directions

WIDTH, HEIGHT = 352, 264
HFOV_DEG, VFOV_DEG = 40.0, 30.0


def o3d301_camera() -> CameraModel:
    """352 x 264 pixels, 40 x 30 degrees, no distortion, radial depth in millimetres."""
    fx = (WIDTH / 2) / np.tan(np.deg2rad(HFOV_DEG / 2))
    fy = (HEIGHT / 2) / np.tan(np.deg2rad(VFOV_DEG / 2))
    return CameraModel(width=WIDTH, height=HEIGHT, fx=float(fx), fy=float(fy),
                       cx=(WIDTH - 1) / 2.0, cy=(HEIGHT - 1) / 2.0, depth="radial", depth_scale=0.001)


@dataclass
class ToFNoise:
    sigma_1m: float = 0.003         # m, range noise at 1 m on a reflectivity-0.5 surface facing the camera
    sigma_min: float = 0.0008       # m
    amplitude_1m: float = 2000.0    # counts at 1 m, reflectivity 0.5, normal incidence
    amplitude_noise: float = 0.03   # relative amplitude noise (plus shot noise)
    min_amplitude: float = 15.0     # below: invalid (too weak)
    min_cos_incidence: float = 0.17  # ~80 deg: grazing returns are invalid
    max_range: float = 8.0          # m
    flying_prob: float = 0.6        # share of edge pixels that become flying pixels
    edge_jump: float = 0.05         # m (and 3 % of range): depth discontinuity that counts as an edge
    multipath: float = 0.008        # m, extra range in a floor/obstacle corner (light bouncing off the
    multipath_length: float = 0.15  # other surface), decaying exponentially over this distance (m)


@dataclass
class ToFFrame:
    depth_m: np.ndarray       # (H,W) float32 measured radial depth, 0 = invalid
    amplitude: np.ndarray     # (H,W) uint16
    confidence: np.ndarray    # (H,W) uint8, bit 0 set = invalid
    hit_world: np.ndarray     # (H,W,3) float32 noise-free hit point of the pixel's centre ray (nan: no hit)
    label: np.ndarray         # (H,W) int32 surface label, -1 = no hit
    valid: np.ndarray         # (H,W) bool
    flying: np.ndarray        # (H,W) bool


@lru_cache(maxsize=4)
def _unit_rays(camera: CameraModel) -> np.ndarray:
    d = ray_directions(camera).reshape(-1, 3)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def render_frame(rc, scene, camera: CameraModel, T_world_camera: np.ndarray, rng: np.random.Generator,
                 noise: ToFNoise | None = None, rc_obstacles=None, exposure: float = 1.0) -> ToFFrame:
    """Ray-cast one frame. rc: open3d.t.geometry.RaycastingScene of scene's mesh (same triangle order);
    rc_obstacles: the obstacle surfaces only (Scene.obstacle_raycasting_scene), for multipath.
    exposure: this frame's exposure relative to the nominal one (more light: brighter, less noisy;
    a close bright surface saturates the 16-bit pixel and is invalid)."""
    import open3d as o3d
    noise = noise or ToFNoise()
    H, W = camera.height, camera.width
    d_cam = _unit_rays(camera)
    R, o = T_world_camera[:3, :3], T_world_camera[:3, 3]
    d_world = np.einsum("ij,kj->ik", d_cam, R)
    rays = np.empty((len(d_world), 6), np.float32)
    rays[:, :3] = o
    rays[:, 3:] = d_world
    ans = rc.cast_rays(o3d.core.Tensor(rays))
    t_hit = ans["t_hit"].numpy().astype(np.float64)
    prim = ans["primitive_ids"].numpy().astype(np.int64)
    normal = ans["primitive_normals"].numpy().astype(np.float64)
    hit = np.isfinite(t_hit) & (prim != rc.INVALID_ID) & (t_hit < noise.max_range)
    prim = np.where(hit, prim, 0)
    r = np.where(hit, t_hit, np.inf)
    p_world = o + d_world * np.where(hit, t_hit, 0.0)[:, None]
    label = np.where(hit, scene.tri_label[prim], -1)

    cos_inc = np.abs(np.einsum("ij,ij->i", normal, d_world))
    refl = np.zeros(len(r))
    refl[hit] = scene.reflectivity(p_world[hit], label[hit])
    ref = noise.amplitude_1m / 0.5
    # the camera's own illumination falls with the square of the range
    amp_true = np.where(hit, exposure * ref * refl * cos_inc / np.maximum(r, 0.05) ** 2, 0.0)
    amp = amp_true * (1 + noise.amplitude_noise * rng.standard_normal(len(r))) \
        + np.sqrt(np.maximum(amp_true, 0)) * rng.standard_normal(len(r))
    saturated = (amp >= 65535).reshape(H, W)      # the pixel's 16-bit well is full: no phase, no range
    amp = np.clip(amp, 0, 65535)

    # range noise ~ 1/sqrt(SNR): sigma_1m at the reference amplitude at 1 m
    sigma = noise.sigma_1m * np.sqrt(noise.amplitude_1m / np.maximum(amp_true, 1e-3))
    sigma = np.maximum(sigma, noise.sigma_min)
    depth = np.where(hit, r + sigma * rng.standard_normal(len(r)), 0.0)
    if noise.multipath > 0 and rc_obstacles is not None:
        # multipath: a concave corner sends light back over a longer second path; the measured range
        # grows near floor/obstacle junctions (floor pixels near a wall, obstacle pixels near the floor)
        gap = np.full(len(r), np.inf)
        floor = hit & (label == 0)
        if floor.any():
            q = o3d.core.Tensor(p_world[floor].astype(np.float32))
            gap[floor] = rc_obstacles.compute_distance(q).numpy()
        ob = hit & (label > 0)
        gap[ob] = np.maximum(p_world[ob, 2], 0.0)
        depth = depth + np.where(hit, noise.multipath * np.exp(-gap / noise.multipath_length), 0.0)

    # flying pixels: a pixel next to a depth discontinuity mixes both returns (amplitude-weighted)
    rr = r.reshape(H, W)
    aa = amp_true.reshape(H, W)
    best_gap = np.zeros((H, W))
    nb_r = np.zeros((H, W))
    nb_a = np.zeros((H, W))
    for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        sh_r = np.full((H, W), np.inf)
        sh_a = np.zeros((H, W))
        ys = slice(max(dy, 0), H + min(dy, 0))
        yd = slice(max(-dy, 0), H + min(-dy, 0))
        xs = slice(max(dx, 0), W + min(dx, 0))
        xd = slice(max(-dx, 0), W + min(-dx, 0))
        sh_r[yd, xd] = rr[ys, xs]
        sh_a[yd, xd] = aa[ys, xs]
        both = np.isfinite(sh_r) & np.isfinite(rr)
        gap = np.zeros((H, W))
        gap[both] = np.abs(sh_r[both] - rr[both])
        better = gap > best_gap
        best_gap = np.where(better, gap, best_gap)
        nb_r = np.where(better, sh_r, nb_r)
        nb_a = np.where(better, sh_a, nb_a)
    edge = best_gap > np.maximum(noise.edge_jump, 0.03 * np.where(np.isfinite(rr), rr, 0))
    flying = edge & (rng.uniform(size=(H, W)) < noise.flying_prob)
    frac = rng.uniform(0.15, 0.85, size=(H, W))       # share of the footprint on the neighbour surface
    wa = (1 - frac) * aa
    wb = frac * nb_a
    mix = (wa * np.where(np.isfinite(rr), rr, 0) + wb * nb_r) / np.maximum(wa + wb, 1e-9)
    depth = depth.reshape(H, W)
    depth = np.where(flying, mix + sigma.reshape(H, W) * rng.standard_normal((H, W)), depth)
    amp = amp.reshape(H, W)
    amp = np.where(flying, wa + wb, amp)

    valid = (hit.reshape(H, W) & (cos_inc.reshape(H, W) >= noise.min_cos_incidence)
             & (amp >= noise.min_amplitude) & ~saturated & (depth > 0.05) & (depth < noise.max_range))
    depth_m = np.where(valid, depth, 0.0).astype(np.float32)
    conf = np.where(valid, 0, 1).astype(np.uint8)
    hit_world = np.where(hit[:, None], p_world, np.nan).reshape(H, W, 3).astype(np.float32)
    return ToFFrame(depth_m, np.round(amp).astype(np.uint16), conf, hit_world,
                    label.reshape(H, W).astype(np.int32), valid, flying & valid)


def exposure_schedule(n: int, max_factor: float, rng: np.random.Generator) -> np.ndarray:
    """(n,) exposure factors of a camera that changes its exposure now and then: levels log-uniform
    within max_factor of each other (max/min <= max_factor), held for 2-12 frames, reached in a jump
    or a ramp of up to 3 frames (auto-exposure). max_factor 1: all ones."""
    if not max_factor >= 1:
        from scanmap.errors import ScanmapError
        raise ScanmapError(f"exposure change {max_factor} must be >= 1 (1 = constant exposure)")
    if n < 1 or max_factor == 1:
        return np.ones(max(n, 0))
    out = np.empty(n)
    level = rng.uniform(0.0, 1.0)
    k = 0
    while k < n:
        hold = int(rng.integers(2, 13))
        out[k:k + hold] = level
        k += hold
        new = rng.uniform(0.0, 1.0)
        ramp = int(rng.integers(0, 4))
        for s in range(1, ramp + 1):
            if k < n:
                out[k] = level + (new - level) * s / (ramp + 1)
                k += 1
        level = new
    return max_factor ** (out - 0.5)


def depth_to_raw(depth_m: np.ndarray, camera: CameraModel) -> np.ndarray:
    """Metres -> stored uint16 units (0 stays invalid)."""
    raw = np.round(depth_m / camera.depth_scale)
    return np.clip(raw, 0, 65535).astype(np.uint16)
