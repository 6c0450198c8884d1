"""A hand-held camera path around the cell: a smooth closed loop (periodic spline) 1-3 m outside the
obstacles, walked at 0.2-0.5 m/s with a smoothly varying speed, the camera looking at a target that
wanders over the obstacles, with a little hand roll. Poses are a continuous function of time, so the
5 Hz frames and the 250 Hz tracker stream sample the same motion.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation

UP = np.array([0.0, 0.0, 1.0])


def look_rotation(forward: np.ndarray, roll: np.ndarray | None = None) -> np.ndarray:
    """Rotation camera->world for an optical frame (x right, y down, z forward) looking along `forward`
    with the image x axis horizontal (then rolled by `roll` rad about the optical axis).
    forward (n,3) -> (n,3,3)."""
    z = forward / np.linalg.norm(forward, axis=1, keepdims=True)
    x = np.cross(z, UP)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=2)
    if roll is not None:
        R = R @ Rotation.from_rotvec(np.outer(roll, [0, 0, 1.0])).as_matrix()
    return R


@dataclass
class CameraPath:
    """T_world_camera(t) for t in [t_start, t_end]."""
    t_start: float
    t_end: float
    _theta_of_s: tuple[np.ndarray, np.ndarray]
    _s_of_t: tuple[np.ndarray, np.ndarray]
    _loop: CubicSpline
    _target: CubicSpline
    _roll: CubicSpline
    static: bool = False

    def positions(self, t: np.ndarray) -> np.ndarray:
        t = self._t(t)
        s = np.interp(t, *self._s_of_t)
        theta = np.interp(s, *self._theta_of_s)
        return self._loop(theta)

    def poses(self, t: np.ndarray) -> np.ndarray:
        """T_world_camera (n,4,4) at times t (n,)."""
        t = self._t(t)
        p = self.positions(t)
        fwd = self._target(t) - p
        R = look_rotation(fwd, self._roll(t))
        T = np.tile(np.eye(4), (len(t), 1, 1))
        T[:, :3, :3] = R
        T[:, :3, 3] = p
        return T

    def _t(self, t) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, float))
        if self.static:
            return np.full_like(t, self.t_start)
        return t


def make_path(seed: int, obstacle_radius: float, half_extent: tuple[float, float], t_start: float,
              t_end: float, speed_range: tuple[float, float] = (0.2, 0.5), static: bool = False) -> CameraPath:
    """A loop at 1.1-1.9 m outside the obstacle disk (so the nearest obstacle is ~1-2 m away and the
    far side ~3-4 m), camera height 1.0-1.7 m, inside the fence with >= 0.5 m margin."""
    rng = np.random.default_rng([seed, 303])
    n_ctrl = 10
    theta_c = np.linspace(0, 2 * np.pi, n_ctrl + 1)
    r0 = obstacle_radius + 1.3
    radius = r0 + rng.uniform(-0.3, 0.3, n_ctrl + 1)
    radius = np.minimum(radius, min(half_extent) - 0.5)
    z = rng.uniform(1.0, 1.7, n_ctrl + 1)
    radius[-1], z[-1] = radius[0], z[0]
    direction = rng.choice([-1.0, 1.0])
    phase0 = rng.uniform(0, 2 * np.pi)
    ang = phase0 + direction * theta_c
    pts = np.c_[radius * np.cos(ang), radius * np.sin(ang), z]
    pts[-1] = pts[0]
    loop = CubicSpline(theta_c, pts, bc_type="periodic")

    # arc length along the loop; allow several laps for long recordings
    th = np.linspace(0, 2 * np.pi, 4001)
    seg = np.linalg.norm(np.diff(loop(th), axis=0), axis=1)
    lap = float(seg.sum())
    dur = max(t_end - t_start, 1e-3)
    laps = int(np.ceil(speed_range[1] * (dur + 2.0) / lap)) + 2
    th_all = np.concatenate([th[:-1] + 2 * np.pi * k for k in range(laps)] + [[2 * np.pi * laps]])
    s_all = np.concatenate([[0.0], np.cumsum(np.tile(seg, laps))])
    s_all = s_all[: len(th_all)]

    # speed: smooth random profile in speed_range, knots every ~2 s
    n_k = max(int(np.ceil(dur / 2.0)) + 2, 3)
    tk = np.linspace(t_start - 1.0, t_end + 1.0, n_k)
    vk = rng.uniform(*speed_range, n_k)
    vs = CubicSpline(tk, vk, bc_type="natural")
    tg = np.arange(t_start - 1.0, t_end + 1.0 + 1e-3, 1e-3)
    v = np.clip(vs(tg), *speed_range)
    s = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(tg))])
    s += rng.uniform(0, lap)          # start anywhere on the loop
    s = np.minimum(s, s_all[-1])

    # look target wanders over the obstacles
    n_t = max(int(np.ceil(dur / 3.0)) + 2, 3)
    tt = np.linspace(t_start - 1.0, t_end + 1.0, n_t)
    rho = 0.6 * obstacle_radius * np.sqrt(rng.uniform(size=n_t))
    phi = rng.uniform(0, 2 * np.pi, n_t)
    tgt = np.c_[rho * np.cos(phi), rho * np.sin(phi), rng.uniform(0.2, 0.8, n_t)]
    target = CubicSpline(tt, tgt, bc_type="natural")
    roll = CubicSpline(tt, np.deg2rad(rng.uniform(-4, 4, n_t)), bc_type="natural")
    return CameraPath(t_start, t_end, (s_all, th_all), (tg, s), loop, target, roll, static)


@dataclass
class CalibrationPath:
    """The camera waved about all three axes in front of the cell, as a camera-to-tracker calibration
    asks for: an arc of +-35 deg about the cell at ``standoff``, nodding +-15 deg and rolling +-30 deg at
    unrelated frequencies, always looking near the cell's centre. (The hand-held walk turns mostly about
    the vertical, which leaves one direction of T_tracker_camera's translation unobservable.)"""
    standoff: float = 2.2
    height: float = 1.3
    static: bool = False

    def poses(self, t: np.ndarray) -> np.ndarray:
        """T_world_camera (n,4,4) at times t (n,)."""
        t = np.atleast_1d(np.asarray(t, float))
        if self.static:
            t = np.zeros_like(t)
        az = np.radians(35) * np.sin(2 * np.pi * t / 9.0)
        p = np.stack([self.standoff * np.cos(az), self.standoff * np.sin(az),
                      self.height + 0.25 * np.sin(2 * np.pi * t / 5.3)], axis=1)
        target = np.stack([0.3 * np.sin(2 * np.pi * t / 4.1), 0.3 * np.cos(2 * np.pi * t / 6.7),
                           0.5 + 0.45 * np.sin(2 * np.pi * t / 3.7)], axis=1)
        R = look_rotation(target - p, np.radians(30) * np.sin(2 * np.pi * t / 3.1))
        T = np.tile(np.eye(4), (len(t), 1, 1))
        T[:, :3, :3] = R
        T[:, :3, 3] = p
        return T

    def positions(self, t: np.ndarray) -> np.ndarray:
        return self.poses(t)[:, :3, 3]
