"""Close passes: the hand-held camera leans in towards what it looks at, then back out.

An integrator scanning a cell steps up to an obstacle to see a detail; the ToF amplitude, which
falls with the square of the range, then spans 100:1 and more within one recording (0.4 m against
the far side at 4 m). The walk of devices/simulator/path.py stays as it is; a pass moves the camera
along its own optical axis with a smooth bump, so it keeps looking at the same target and the pose
stays a continuous function of time (tracker stream and frames sample the same motion).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

PASS_SECONDS = (2.5, 4.0)      # duration of one pass (in and out), at least
CLOSEST_M = (0.35, 0.6)        # range to the nearest surface seen at the pass's closest point
CLEARANCE_M = 0.2              # the camera never comes nearer than this to any surface
MAX_SHIFT_M = 2.0              # a person leans and steps in, does not cross the cell
PEAK_SPEED = 0.7               # m/s along the optical axis at the steepest point of a pass


@dataclass
class ClosePass:
    t_mid: float
    half_width: float        # s: the bump rises over [t_mid - half_width, t_mid]
    shift: float             # m along the optical axis at t_mid

    def weight(self, t: np.ndarray) -> np.ndarray:
        x = np.clip((t - self.t_mid) / self.half_width, -1.0, 1.0)
        return 0.5 * (1.0 + np.cos(np.pi * x))          # raised cosine: smooth in, smooth out


@dataclass
class ClosePassPath:
    """A camera path (anything with poses(t) -> (n,4,4) T_world_camera) with close passes added."""
    base: object
    passes: list[ClosePass] = field(default_factory=list)

    def poses(self, t: np.ndarray) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, float))
        T = self.base.poses(t)
        if getattr(self.base, "static", False):
            return T
        s = np.zeros(len(t))
        for p in self.passes:
            s += p.shift * p.weight(t)
        T[:, :3, 3] += T[:, :3, 2] * s[:, None]
        return T

    def positions(self, t: np.ndarray) -> np.ndarray:
        return self.poses(t)[:, :3, 3]


def _nearest_seen(rc, T_world_camera: np.ndarray, camera, step: int = 16) -> float:
    """Smallest range along a coarse grid of the camera's rays (inf when nothing is hit)."""
    import open3d as o3d
    from scanmap.camera import ray_directions
    d = ray_directions(camera)[::step, ::step].reshape(-1, 3)
    d = d / np.linalg.norm(d, axis=1, keepdims=True) @ T_world_camera[:3, :3].T
    rays = np.hstack([np.broadcast_to(T_world_camera[:3, 3], d.shape), d]).astype(np.float32)
    t_hit = rc.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    return float(np.min(t_hit)) if np.isfinite(t_hit).any() else float("inf")


def _clearance(rc, p_world: np.ndarray) -> float:
    import open3d as o3d
    return float(rc.compute_distance(o3d.core.Tensor(p_world.reshape(1, 3).astype(np.float32))).numpy()[0])


def plan_close_passes(base, rc, camera, t_start: float, t_end: float, n: int,
                      rng: np.random.Generator) -> list[ClosePass]:
    """n passes, one in each n-th of [t_start, t_end], each bringing the nearest surface in view to
    0.35-0.6 m (less deep where that would take a step of more than MAX_SHIFT_M or bring the camera
    within CLEARANCE_M of any surface), at most PEAK_SPEED fast. rc: RaycastingScene of the scene."""
    out: list[ClosePass] = []
    if n <= 0 or t_end <= t_start:
        return out
    seg = (t_end - t_start) / n
    for k in range(n):
        # lean in where the view is already nearest: at the best of a few times in this n-th
        t_c = t_start + (k + rng.uniform(0.2, 0.8, 5)) * seg
        near = [_nearest_seen(rc, T, camera) for T in base.poses(t_c)]
        t_mid = float(t_c[int(np.argmin(near))])
        closest = rng.uniform(*CLOSEST_M)
        shift = min(_pass_depth(rc, base.poses(np.array([t_mid]))[0], camera, closest), MAX_SHIFT_M)
        # a raised cosine of half-width h over a shift s peaks at pi s / (2 h)
        half = max(rng.uniform(*PASS_SECONDS) / 2, np.pi * shift / (2 * PEAK_SPEED))
        if shift > 0.05:
            out.append(ClosePass(t_mid, float(half), float(shift)))
    return out


def _pass_depth(rc, T_world_camera: np.ndarray, camera, closest: float) -> float:
    """How far to move along the optical axis so that the nearest surface in view is `closest` away
    (what is nearest changes as the camera moves in: a few secant steps), never nearer than
    CLEARANCE_M to any surface."""
    z, p0 = T_world_camera[:3, 2], T_world_camera[:3, 3]

    def nearest(s):
        T = T_world_camera.copy()
        T[:3, 3] = p0 + z * s
        return _nearest_seen(rc, T, camera)

    ok, s = 0.0, 0.0
    for _ in range(8):
        r = nearest(s)
        if not np.isfinite(r):
            return 0.0
        if r >= 0.9 * closest and _clearance(rc, p0 + z * s) >= CLEARANCE_M:
            ok = s
            if r <= 1.1 * closest:
                break
            s += r - closest
        else:
            s = 0.5 * (ok + s)          # overshot: back off halfway to the last good depth
    return ok
