"""IMU fusion: poses at IMU rate between the light solves (gyro-propagated orientation).

Between two valid light poses the orientation is the last light orientation rotated by the
integrated body-frame gyro; the position is held (or, optionally, extrapolated with the velocity
of the last two light poses: on the shared recordings that adds more noise than it removes).
Every new light pose resets both, so no drift accumulates beyond one sweep cycle.
Gyro scale: 2000 deg/s full scale over int16 (checked against the calibrated `I` lines of
lh1_test_cal.rec.gz); gyro bias from the device config `imu.gyro_bias` (rad/s).
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from .model import TrackedObject, pose_frame
from .reports import GYRO_LSB_RAD
from .solver import PoseSolution

TICK_HZ = 48e6


def gyro_in_pose_frame(cfg: dict, gyro_raw: np.ndarray, frame: str = "head") -> np.ndarray:
    """Raw int16 gyro counts (n,3) in the IMU frame -> rad/s (n,3) in the object's pose frame."""
    from scanmap.geometry import invert
    bias = np.asarray(cfg.get("imu", {}).get("gyro_bias", [0, 0, 0]), float)
    w_imu = np.asarray(gyro_raw, float) * GYRO_LSB_RAD - bias
    R = (invert(pose_frame(cfg, frame)) @ pose_frame(cfg, "imu"))[:3, :3]
    return w_imu @ R.T


def device_to_host_time(timecode: np.ndarray, t_host: np.ndarray) -> np.ndarray:
    """Map 48 MHz device ticks (32-bit, wrapping) onto host seconds (lower envelope of the delay)."""
    tc = np.asarray(timecode, np.int64)
    d = np.diff(tc)
    d = np.where(d < -(1 << 31), d + (1 << 32), d)
    s = np.r_[0, np.cumsum(d)] / TICK_HZ
    # USB only ever delays: the smallest host-minus-device offset is the closest to the truth
    return s + np.min(np.asarray(t_host, float) - s)


def fuse_imu(sol: PoseSolution, t_imu: np.ndarray, omega: np.ndarray, max_gap_s: float = 0.1,
             extrapolate: bool = False):
    """(t (n,), T_world_obj (n,4,4), valid (n,)) at the IMU sample times `t_imu` (n,), gyro rad/s (n,3).

    Samples with no valid light pose within `max_gap_s` before them are marked invalid.
    """
    v = np.flatnonzero(sol.valid)
    n = len(t_imu)
    T = np.tile(np.eye(4), (n, 1, 1))
    ok = np.zeros(n, bool)
    if len(v) == 0 or n == 0:
        return np.asarray(t_imu, float), T, ok
    tl = sol.t[v]
    Tl = sol.T_world_obj[v]
    k = np.searchsorted(tl, t_imu, side="right") - 1          # last light pose at or before each sample
    dt_imu = np.r_[0.0, np.diff(t_imu)]
    R_cur, seg = None, -1
    for i in range(n):
        ki = k[i]
        if ki < 0 or t_imu[i] - tl[ki] > max_gap_s:
            seg = -1
            continue
        if ki != seg:
            seg, R_cur = ki, Rotation.from_matrix(Tl[ki][:3, :3])
            t_last = tl[ki]
        else:
            R_cur = R_cur * Rotation.from_rotvec(omega[i] * dt_imu[i])
        vel = np.zeros(3)
        if extrapolate and ki > 0 and tl[ki] - tl[ki - 1] < max_gap_s:
            vel = (Tl[ki][:3, 3] - Tl[ki - 1][:3, 3]) / (tl[ki] - tl[ki - 1])
        T[i, :3, :3] = R_cur.as_matrix()
        T[i, :3, 3] = Tl[ki][:3, 3] + vel * (t_imu[i] - t_last)
        ok[i] = True
    return np.asarray(t_imu, float), T, ok
