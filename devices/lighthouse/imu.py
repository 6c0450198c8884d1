"""IMU fusion: poses at IMU rate between the light solves (gyro-propagated orientation).

Between two valid light poses the orientation is the last light orientation rotated by the
integrated body-frame gyro; the position is held (or, optionally, extrapolated with the velocity
of the last two light poses: on the shared recordings that adds more noise than it removes).
Every new light pose resets both, so no drift accumulates beyond one sweep cycle.
Gyro scale: the range the device reports (`IMU_SCALES`, 250 * 2^mode deg/s full scale over int16),
else its class's default (an HMD's 500 deg/s, other devices' 2000 deg/s: libsurvive's config loader;
lh1_test_cal.rec.gz's calibrated `I` lines give 500 for its HMD); gyro bias from the device config
`imu.gyro_bias` (rad/s).
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from .model import TrackedObject, pose_frame
from .solver import PoseSolution, _rotvecs_to_R

TICK_HZ = 48e6


GYRO_RANGE_DEG_S = (250.0, 500.0, 1000.0, 2000.0)     # by the device's gyro range mode (IMU_SCALES)


def gyro_lsb_rad(cfg: dict, gyro_mode=None) -> float:
    """rad/s per raw gyro count: from the range mode the device reports (0..3), else its class's default.

    Devices report their range (feature report 0x01; a `.rec` keeps it as `IMU_SCALES g a`): haagh's Index
    HMD reads mode 1 (500 deg/s), its controllers mode 3. Without it, libsurvive's defaults by the config's
    `device_class`: "hmd" 500 deg/s (the Index's and the Vive's HMD), anything else 2000 deg/s.
    """
    try:
        mode = int(gyro_mode) if gyro_mode is not None else -1
    except (TypeError, ValueError, OverflowError):      # NaN, garbage: fall back to the class
        mode = -1
    if 0 <= mode < len(GYRO_RANGE_DEG_S):
        deg = GYRO_RANGE_DEG_S[mode]
    else:
        deg = 500.0 if str(cfg.get("device_class", "")).lower() == "hmd" else 2000.0
    return float(np.radians(deg) / 32768.0)


def gyro_in_pose_frame(cfg: dict, gyro_raw: np.ndarray, frame: str = "head", gyro_mode=None) -> np.ndarray:
    """Raw int16 gyro counts (n,3) in the IMU frame -> rad/s (n,3) in the object's pose frame.

    `gyro_mode`: the device's reported range mode (see `gyro_lsb_rad`), None if unknown.
    """
    from scanmap.geometry import invert
    bias = np.asarray(cfg.get("imu", {}).get("gyro_bias", [0, 0, 0]), float)
    w_imu = np.asarray(gyro_raw, float) * gyro_lsb_rad(cfg, gyro_mode) - bias
    R = (invert(pose_frame(cfg, frame)) @ pose_frame(cfg, "imu"))[:3, :3]
    return w_imu @ R.T


ACC_RANGE_G = (2.0, 4.0, 8.0, 16.0)      # by the device's accelerometer range mode (IMU_SCALES)


def acc_lsb_ms2(cfg: dict, acc_mode=None) -> float:
    """m/s^2 per raw accelerometer count: 2 * 2^mode g full scale over int16, from the mode the device
    reports, else its class's: an HMD's 4 g (mode 1: the Index and Vive HMDs read ~8192 counts at rest),
    other devices' 8 g (mode 2: ~4096 counts; haagh's controllers report mode 2, its Index HMD mode 1)."""
    try:
        mode = int(acc_mode) if acc_mode is not None else -1
    except (TypeError, ValueError, OverflowError):
        mode = -1
    if not 0 <= mode < len(ACC_RANGE_G):
        mode = 1 if str(cfg.get("device_class", "")).lower() == "hmd" else 2
    return float(ACC_RANGE_G[mode] * 9.80665 / 32768.0)


def acc_in_imu_frame(cfg: dict, acc_raw: np.ndarray, acc_mode=None) -> np.ndarray:
    """Raw int16 accelerometer counts (n,3) -> specific force (n,3) m/s^2 in the IMU frame, with the
    config's per-axis `imu.acc_scale` and `imu.acc_bias` (m/s^2) applied."""
    imu = cfg.get("imu", {}) or {}
    scale = np.asarray(imu.get("acc_scale", [1, 1, 1]), float)
    bias = np.asarray(imu.get("acc_bias", [0, 0, 0]), float)
    return np.asarray(acc_raw, float) * acc_lsb_ms2(cfg, acc_mode) * scale - bias


def gyro_saturated(gyro_raw: np.ndarray, limit: int = 32000) -> np.ndarray:
    """(n,) bool: raw int16 gyro samples (n,3) at full scale on any axis (the true rate is unknown)."""
    g = np.asarray(gyro_raw, float).reshape(-1, 3)
    return np.abs(g).max(axis=1, initial=0) >= limit


def device_to_host_time(timecode: np.ndarray, t_host: np.ndarray, max_disagree_s: float = 0.25) -> np.ndarray:
    """Map 48 MHz device ticks (32-bit, wrapping) onto host seconds (lower envelope of the delay).

    Where the device clock steps (a restart, a mode switch) so that its advance disagrees with the
    host's by more than `max_disagree_s`, a new stretch starts with its own offset.
    """
    return HostClock(max_disagree_s).map(timecode, t_host)


def _steps(timecode, t_host, last: tuple | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(ticks (n,) int64, host s (n,), steps (n-1,) between the ticks, or (n,) from `last`'s (ticks first) when a
    part goes on), 32-bit wraps undone."""
    tc = np.asarray(timecode, np.int64)
    d = np.diff(tc if last is None else np.r_[last[0], tc])
    return tc, np.asarray(t_host, float), np.where(d < -(1 << 31), d + (1 << 32), d)


class HostClock:
    """`device_to_host_time` over a stream read in parts: `map` each part in order; a stretch that goes on
    from the last part keeps its offset, lowered where the new part's delays are smaller (the parts
    already mapped keep theirs: on a clean stream the lower envelope is reached within seconds).
    One part mapped alone gives exactly `device_to_host_time`."""

    def __init__(self, max_disagree_s: float = 0.25):
        self.max_disagree_s = max_disagree_s
        self.last: tuple[int, float, float, float] | None = None     # (ticks, s, host s, offset) of the last sample

    def map(self, timecode: np.ndarray, t_host: np.ndarray) -> np.ndarray:
        if not len(timecode):
            return np.zeros(0)
        prev = self.last
        tc, th, d = _steps(timecode, t_host, prev)
        s = np.cumsum(d) / TICK_HZ
        s = np.r_[0, s] if prev is None else prev[1] + s
        step_h = np.diff(th if prev is None else np.r_[prev[2], th])
        step_s = np.diff(s) if prev is None else np.r_[s[0] - prev[1], np.diff(s)]
        brk = np.flatnonzero(np.abs(step_s - step_h) > self.max_disagree_s) + (1 if prev is None else 0)
        out = np.empty(len(s))
        starts = np.unique(np.r_[0, brk])
        for a, b in zip(starts, np.r_[starts[1:], len(s)]):
            # USB only ever delays: the smallest host-minus-device offset is the closest to the truth
            off = np.min(th[a:b] - s[a:b])
            if a == 0 and prev is not None and not (len(brk) and brk[0] == 0):
                off = min(off, prev[3])
            out[a:b] = s[a:b] + off
        self.last = (int(tc[-1]), float(s[-1]), float(th[-1]), float(out[-1] - s[-1]))
        return out


class RunningClock:
    """Device ticks onto host seconds causally: each sample takes the smallest host-minus-device offset of its
    stretch (as `HostClock` cuts them) up to and including itself. Early samples of a stretch come a little late
    (until a sample with the link's least delay has been seen: on the shared RF captures within a fraction of a
    second), but a stream mapped in parts gets exactly the times of one mapped whole (integer ticks carried from
    part to part), so a capture's light solved in parts is the one solved whole."""

    def __init__(self, max_disagree_s: float = 0.25):
        self.max_disagree_s = max_disagree_s
        self.last: tuple[int, int, float, float] | None = None     # (ticks, ticks since the first, host s, offset)

    def map(self, timecode: np.ndarray, t_host: np.ndarray) -> np.ndarray:
        """(n,) host s of the ticks `timecode` (n,) (32-bit wrapping or unwrapped) that arrived at `t_host` (n,)."""
        if not len(timecode):
            return np.zeros(0)
        prev = self.last
        tc, th, d = _steps(timecode, t_host, prev)
        cum = np.r_[0, np.cumsum(d)] if prev is None else prev[1] + np.cumsum(d)
        s = cum / TICK_HZ
        s_before, h_before = (s[0], th[0]) if prev is None else (prev[1] / TICK_HZ, prev[2])
        new = np.abs(np.diff(np.r_[s_before, s]) - np.diff(np.r_[h_before, th])) > self.max_disagree_s
        if prev is None:
            new[0] = True
        off = th - s
        if prev is not None and not new[0]:
            off[0] = min(off[0], prev[3])         # the stretch goes on from the last part: its least offset so far
        starts = np.flatnonzero(new) if new[0] else np.r_[0, np.flatnonzero(new)]
        for a, b in zip(starts, np.r_[starts[1:], len(s)]):
            off[a:b] = np.minimum.accumulate(off[a:b])
        self.last = (int(tc[-1]), int(cum[-1]), float(th[-1]), float(off[-1]))
        return s + off


def host_time(clocks: dict | None, key, timecode: np.ndarray, t_host: np.ndarray) -> np.ndarray:
    """`device_to_host_time`, or with `clocks` (a dict kept across the parts of a stream) the part mapped by its
    `HostClock` under `key` (one clock per table: each table's delays are its own)."""
    if clocks is None:
        return device_to_host_time(timecode, t_host)
    return clocks.setdefault(key, HostClock()).map(timecode, t_host)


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


def _hermite(t, t0, t1, p0, p1, m0, m1):
    """Cubic Hermite between (t0, p0, velocity m0) and (t1, p1, m1); all (n,) / (n,3)."""
    h = (t1 - t0)[:, None]
    s = ((t - t0) / (t1 - t0))[:, None]
    s2, s3 = s * s, s * s * s
    return (2 * s3 - 3 * s2 + 1) * p0 + (s3 - 2 * s2 + s) * h * m0 + (-2 * s3 + 3 * s2) * p1 + (s3 - s2) * h * m1


def imu_rate_poses(sol: PoseSolution, t_imu: np.ndarray, omega: np.ndarray, max_gap_s: float = 0.1):
    """Poses at the IMU sample times between optical fixes: (t (n,), T_world_obj (n,4,4), valid (n,)).

    For a recording solved after the fact. Between two valid optical poses less than `max_gap_s`
    apart, the orientation is the first one carried by the integrated body-frame gyro `omega`
    (n,3) rad/s, with the mismatch at the second spread linearly over the interval (so it meets
    both fixes and takes the gyro's shape in between); the position is the cubic Hermite curve
    through the two with the velocities of the neighbouring fixes. After the last fix of a run
    the gyro carries the orientation and the position is held, up to `max_gap_s`. Samples farther
    from a fix are not valid. The gyro integral is a sum of rotation vectors: first order over an
    interval, whose error the end correction removes.
    """
    order = np.argsort(np.asarray(t_imu, float), kind="stable")
    t = np.asarray(t_imu, float)[order]
    w = np.asarray(omega, float)[order]
    n = len(t)
    T = np.tile(np.eye(4), (n, 1, 1))
    v = np.flatnonzero(sol.valid)
    if len(v) == 0 or n == 0:
        return t, T, np.zeros(n, bool)
    tl, Tl = sol.t[v], sol.T_world_obj[v]
    pl = Tl[:, :3, 3]
    k = np.searchsorted(tl, t, side="right") - 1
    ok = (k >= 0) & (t - tl[np.maximum(k, 0)] <= max_gap_s)
    kk = np.maximum(k, 0)
    nxt = np.minimum(kk + 1, len(tl) - 1)
    inter = ok & (kk + 1 < len(tl)) & (tl[nxt] - tl[kk] <= max_gap_s)
    # integrated gyro S(t) (body frame, rotation-vector sum); the rotation since fix k is S(t) - S(t_k)
    S = np.vstack([np.zeros(3), np.cumsum(w[1:] * np.diff(t)[:, None], axis=0)])
    S_at = lambda tq: np.stack([np.interp(tq, t, S[:, j]) for j in range(3)], 1)
    # per fix: the gyro's rotation to the next fix and its mismatch there (body frame)
    R_l = Tl[:, :3, :3]
    S_l = S_at(tl)
    nx = np.minimum(np.arange(len(tl)) + 1, len(tl) - 1)
    R_end = R_l @ _rotvecs_to_R(S_l[nx] - S_l)
    corr = Rotation.from_matrix(np.transpose(R_end, (0, 2, 1)) @ R_l[nx]).as_rotvec()
    s = np.where(inter, (t - tl[kk]) / np.maximum(tl[nxt] - tl[kk], 1e-9), 0.0)
    R = R_l[kk] @ _rotvecs_to_R(S - S_l[kk]) @ _rotvecs_to_R(corr[kk] * s[:, None])
    # velocities at the fixes from their neighbours (one-sided at the ends of the list)
    vel = np.gradient(pl, tl, axis=0) if len(tl) > 1 else np.zeros_like(pl)
    p = pl[kk].copy()
    if inter.any():
        i = inter
        p[i] = _hermite(t[i], tl[kk[i]], tl[nxt[i]], pl[kk[i]], pl[nxt[i]], vel[kk[i]], vel[nxt[i]])
    T[:, :3, :3] = R
    T[:, :3, 3] = p
    return t, T, ok
