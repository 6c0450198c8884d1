"""6-DoF pose of a tracked object from sweep angles, one solve per sweep cycle.

Levenberg-Marquardt (scipy.optimize.least_squares, method "lm") on the angle reprojection error
with the LH1/LH2 models, warm-started from the previous pose; a fresh start (first pose, or after
tracking was lost) is seeded by triangulating the sensors' mean ray per base station and trying a
set of orientations. Measurements with large residuals are dropped and the pose re-solved; each
pose carries its quality (rms residual, sensors and measurements used, stations seen).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from . import lh1, lh2
from .basestation import BaseStation
from .model import TrackedObject


@dataclass
class SolverConfig:
    cycle_s: float = 0.02              # measurements binned into windows of this length (one rotor turn)
    min_measurements: int = 8          # fewer angles than this: no pose
    min_sensors: int = 4
    max_rms_rad: float = 0.004         # pose invalid above this rms residual
    outlier_rad: float = 0.005         # residuals above max(this, 4 * robust sigma) are rejected
    max_outlier_rounds: int = 3
    reseed_after_s: float = 0.3        # no valid pose for this long: seed from scratch
    max_jump_m: float = 0.5            # a warm-started solve that moves farther is re-seeded


@dataclass
class PoseSolution:
    """Per-cycle poses. `T_world_obj` is the object's pose frame (see model.TrackedObject)."""
    t: np.ndarray            # (n,)
    T_world_obj: np.ndarray  # (n,4,4)
    valid: np.ndarray        # (n,) bool
    rms_rad: np.ndarray      # (n,)
    sensors: np.ndarray      # (n,) distinct sensors used
    measurements: np.ndarray # (n,) angles used
    stations: np.ndarray     # (n,) stations seen
    rejected: np.ndarray     # (n,) angles rejected as outliers

    def __len__(self) -> int:
        return len(self.t)


def _rotvec_to_R(w: np.ndarray) -> np.ndarray:
    th = np.sqrt(w @ w)
    if th < 1e-12:
        return np.eye(3)
    k = w / th
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * (K @ K)


def _rotvecs_to_R(W: np.ndarray) -> np.ndarray:
    """Rodrigues for a batch of rotation vectors (k,3) -> (k,3,3)."""
    th = np.sqrt(np.einsum("ki,ki->k", W, W))
    small = th < 1e-12
    k = W / np.where(small, 1.0, th)[:, None]
    K = np.zeros((len(W), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    s, c = np.sin(th)[:, None, None], (1 - np.cos(th))[:, None, None]
    R = np.eye(3) + s * K + c * (K @ K)
    R[small] = np.eye(3)
    return R


class CycleProblem:
    """Angles of one cycle, with the per-measurement station data gathered once."""

    def __init__(self, obj: TrackedObject, stations: list[BaseStation], lh: np.ndarray,
                 sensor: np.ndarray, axis: np.ndarray, angle: np.ndarray, arrays=None):
        self.lh, self.sensor, self.axis, self.angle = lh, sensor, axis, angle
        self.p_obj = obj.points[sensor]
        T, cal, gens = arrays if arrays is not None else station_arrays(stations)
        self.R_lh = T[lh, :3, :3]
        self.t_lh = T[lh, :3, 3]
        self.cal = cal[lh, axis]       # (m,7)
        gens = gens[lh]
        self.g2 = gens == 2
        self.all_g2 = bool(self.g2.all())

    def predict(self, x: np.ndarray) -> np.ndarray:
        R = _rotvec_to_R(x[:3])
        p_world = self.p_obj @ R.T + x[3:]
        p_lh = np.einsum("mij,mj->mi", self.R_lh, p_world) + self.t_lh
        out = np.empty(len(p_lh))
        g2 = self.g2
        if g2.all():
            return lh2.reproject_axis(p_lh, self.cal, self.axis)
        if not g2.any():
            return lh1.reproject_axis(p_lh, self.cal, self.axis)
        out[g2] = lh2.reproject_axis(p_lh[g2], self.cal[g2], self.axis[g2])
        out[~g2] = lh1.reproject_axis(p_lh[~g2], self.cal[~g2], self.axis[~g2])
        return out

    def residual(self, x: np.ndarray) -> np.ndarray:
        d = self.predict(x) - self.angle
        return (d + np.pi) % (2 * np.pi) - np.pi

    def jacobian(self, x: np.ndarray, h: float = 1e-7) -> np.ndarray:
        """Forward-difference Jacobian (m,6), all six perturbations evaluated in one batch."""
        X = np.tile(x, (7, 1))
        X[1:] += np.eye(6) * h
        F = self.predict_batch(X)
        return ((F[1:] - F[0]) / h).T

    def predict_batch(self, X: np.ndarray) -> np.ndarray:
        """Angles (k,m) for k parameter vectors (k,6)."""
        k, m = len(X), len(self.angle)
        R = _rotvecs_to_R(X[:, :3])                                           # (k,3,3)
        p_world = np.einsum("kij,mj->kmi", R, self.p_obj) + X[:, None, 3:]    # (k,m,3)
        p_lh = np.einsum("mij,kmj->kmi", self.R_lh, p_world) + self.t_lh
        flat = p_lh.reshape(-1, 3)
        cal = np.tile(self.cal, (k, 1))
        axis = np.tile(self.axis, k)
        if self.all_g2:
            return lh2.reproject_axis(flat, cal, axis).reshape(k, m)
        g2 = np.tile(self.g2, k)
        out = np.empty(len(flat))
        if g2.any():
            out[g2] = lh2.reproject_axis(flat[g2], cal[g2], axis[g2])
        if (~g2).any():
            out[~g2] = lh1.reproject_axis(flat[~g2], cal[~g2], axis[~g2])
        return out.reshape(k, m)

    def subset(self, keep: np.ndarray) -> "CycleProblem":
        c = object.__new__(CycleProblem)
        for k in ("lh", "sensor", "axis", "angle", "p_obj", "R_lh", "t_lh", "cal", "g2"):
            setattr(c, k, getattr(self, k)[keep])
        c.all_g2 = self.all_g2
        return c


def station_arrays(stations: list[BaseStation]):
    """(T_lh_world (k,4,4), cal (k,2,7), gen (k,)) of stations; stations without a pose get identity."""
    T = np.stack([s.T_lh_world if s.T_world_lh is not None else np.eye(4) for s in stations])
    return T, np.stack([s.cal for s in stations]), np.array([s.gen for s in stations])


def _ideal_ray(angle0: float, angle1: float, gen: int) -> np.ndarray:
    """Unit direction (station frame) of a point whose two axis angles are given (no calibration)."""
    if gen == 2:
        B = 0.5 * (angle0 + angle1) + np.pi / 2
        s = np.sin(0.5 * (angle1 - angle0)) / np.tan(np.pi / 6)
        s = np.clip(s, -0.95, 0.95)
        X, Z = np.cos(B), np.sin(B)
        Y = s / np.sqrt(max(1 - s * s, 1e-6))
        v = np.array([X, Y, -Z])
    else:
        v = np.array([np.tan(-angle0), np.tan(angle1), -1.0])
    return v / np.linalg.norm(v)


_ORIENTATION_SEEDS = Rotation.from_euler(
    "zyx", [[a, b, c] for a in (0, 90, 180, 270) for b in (0, 90, 180, 270) for c in (0, 90)], degrees=True
).as_rotvec()


def seed_position(prob: CycleProblem, stations: list[BaseStation]) -> np.ndarray:
    """World position guess: closest point of the per-station mean rays (2 m along one ray if only one)."""
    origins, dirs = [], []
    for k in np.unique(prob.lh):
        m = prob.lh == k
        a0 = prob.angle[m & (prob.axis == 0)]
        a1 = prob.angle[m & (prob.axis == 1)]
        if len(a0) == 0 or len(a1) == 0:
            continue
        st = stations[int(k)]
        v = _ideal_ray(float(np.median(a0)), float(np.median(a1)), st.gen)
        origins.append(st.T_world_lh[:3, 3])
        dirs.append(st.T_world_lh[:3, :3] @ v)
    if not dirs:
        k = int(prob.lh[0])
        st = stations[k]
        return st.T_world_lh[:3, 3] + st.T_world_lh[:3, :3] @ np.array([0, 0, -2.0])
    if len(dirs) == 1:
        return origins[0] + 2.0 * dirs[0]
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for o, d in zip(origins, dirs):
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ o
    return np.linalg.lstsq(A, b, rcond=None)[0]


def _fit(prob: CycleProblem, x0: np.ndarray, max_nfev: int = 60):
    # tolerances of 1e-6 relative: micrometres on positions of metres, far below the sensor noise
    r = least_squares(prob.residual, x0, jac=prob.jacobian, method="lm", max_nfev=max_nfev,
                      ftol=1e-6, xtol=1e-6, gtol=1e-8)
    return r.x, r.fun


def solve_cycle(prob: CycleProblem, stations: list[BaseStation], cfg: SolverConfig,
                x_prior: np.ndarray | None = None):
    """Solve one cycle. Returns (x (6,) rotvec+t or None, residuals, keep mask)."""
    m = len(prob.angle)
    keep = np.ones(m, bool)
    if m < cfg.min_measurements or len(np.unique(prob.sensor)) < cfg.min_sensors:
        return None, None, keep
    x = None
    if x_prior is not None:
        x, f = _fit(prob, x_prior, max_nfev=40)
        if np.linalg.norm(x[3:] - x_prior[3:]) > cfg.max_jump_m or np.sqrt(np.mean(f ** 2)) > 4 * cfg.max_rms_rad:
            x = None
    if x is None:
        p0 = seed_position(prob, stations)
        best = None
        for w in _ORIENTATION_SEEDS:
            xs, f = _fit(prob, np.concatenate([w, p0]), max_nfev=25)
            c = float(np.sum(f ** 2))
            if best is None or c < best[0]:
                best = (c, xs)
        x, f = _fit(prob, best[1], max_nfev=100)
    sub = prob
    for _ in range(cfg.max_outlier_rounds):
        res = np.abs(sub.residual(x))
        sigma = 1.4826 * np.median(res)
        bad = res > max(cfg.outlier_rad, 4 * sigma)
        if not bad.any() or keep.sum() - bad.sum() < cfg.min_measurements:
            break
        idx = np.flatnonzero(keep)
        keep[idx[bad]] = False
        sub = prob.subset(keep)
        x, _ = _fit(sub, x, max_nfev=40)
    return x, sub.residual(x), keep


def cycle_bounds(t: np.ndarray, cycle_s: float) -> np.ndarray:
    """Start indices of consecutive windows of `cycle_s` over sorted times `t`."""
    if len(t) == 0:
        return np.zeros(0, int)
    k = np.floor((t - t[0]) / cycle_s).astype(np.int64)
    return np.flatnonzero(np.r_[True, k[1:] != k[:-1]])


@dataclass
class CycleResult:
    t: float
    T_world_obj: np.ndarray
    valid: bool
    rms_rad: float
    sensors: int
    measurements: int
    stations: int
    rejected: int


class CycleSolver:
    """Solves consecutive cycles, warm-starting each from the last valid pose (state for live use)."""

    def __init__(self, obj: TrackedObject, stations: list[BaseStation], cfg: SolverConfig | None = None):
        self.obj, self.stations, self.cfg = obj, stations, cfg or SolverConfig()
        self.x_prev: np.ndarray | None = None
        self.t_prev = -np.inf
        self.arrays = station_arrays(stations)

    def filter(self, t, lh, sensor, axis, angle):
        """Sorted arrays without unknown sensors, non-finite angles or stations without a pose."""
        order = np.argsort(t, kind="stable")
        t, lh, sensor, axis, angle = (np.asarray(a)[order] for a in (t, lh, sensor, axis, angle))
        ok = (sensor >= 0) & (sensor < self.obj.sensor_count) & np.isfinite(angle) & (lh >= 0) & (lh < len(self.stations))
        if len(lh):
            has_pose = np.array([s.T_world_lh is not None for s in self.stations] + [False])
            ok &= has_pose[np.where(ok, lh, -1).astype(int)]
        return t[ok], lh[ok].astype(int), sensor[ok].astype(int), axis[ok].astype(int), angle[ok]

    def solve(self, t, lh, sensor, axis, angle) -> CycleResult:
        """One cycle's (already filtered) measurements -> pose and quality."""
        t_c = float(np.median(t)) if len(t) else float("nan")
        # a sensor seen twice on one axis in a window (window straddles two turns): keep the last
        key = (lh * 64 + sensor) * 2 + axis
        _, last = np.unique(key[::-1], return_index=True)
        pick = np.sort(len(key) - 1 - last)
        prob = CycleProblem(self.obj, self.stations, lh[pick], sensor[pick], axis[pick], angle[pick], self.arrays)
        prior = self.x_prev if t_c - self.t_prev < self.cfg.reseed_after_s else None
        x, res, keep = solve_cycle(prob, self.stations, self.cfg, prior)
        if x is None:
            return CycleResult(t_c, np.eye(4), False, float("nan"), 0, 0, 0, 0)
        rms = float(np.sqrt(np.mean(res ** 2)))
        T = np.eye(4)
        T[:3, :3] = _rotvec_to_R(x[:3])
        T[:3, 3] = x[3:]
        sensors = len(np.unique(prob.sensor[keep]))
        valid = rms <= self.cfg.max_rms_rad and sensors >= self.cfg.min_sensors
        if valid:
            self.x_prev, self.t_prev = x, t_c
        return CycleResult(t_c, T, valid, rms, sensors, int(keep.sum()), len(np.unique(prob.lh[keep])),
                           int((~keep).sum()))


def solve_measurements(obj: TrackedObject, stations: list[BaseStation], t: np.ndarray, lh: np.ndarray,
                       sensor: np.ndarray, axis: np.ndarray, angle: np.ndarray,
                       cfg: SolverConfig | None = None) -> PoseSolution:
    """Poses per cycle from angle measurements (all (m,) arrays; `lh` indexes `stations`)."""
    cs = CycleSolver(obj, stations, cfg)
    t, lh, sensor, axis, angle = cs.filter(t, lh, sensor, axis, angle)
    starts = cycle_bounds(t, cs.cfg.cycle_s)
    ends = np.r_[starts[1:], len(t)]
    n = len(starts)
    out = PoseSolution(np.zeros(n), np.tile(np.eye(4), (n, 1, 1)), np.zeros(n, bool), np.full(n, np.nan),
                       np.zeros(n, int), np.zeros(n, int), np.zeros(n, int), np.zeros(n, int))
    for i, (a, b) in enumerate(zip(starts, ends)):
        r = cs.solve(t[a:b], lh[a:b], sensor[a:b], axis[a:b], angle[a:b])
        out.t[i], out.T_world_obj[i], out.valid[i], out.rms_rad[i] = r.t, r.T_world_obj, r.valid, r.rms_rad
        out.sensors[i], out.measurements[i], out.stations[i], out.rejected[i] = \
            r.sensors, r.measurements, r.stations, r.rejected
    return out
