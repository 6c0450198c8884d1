"""6-DoF pose of a tracked object from sweep angles, one solve per sweep cycle, in bounded time.

Levenberg-Marquardt on the angle reprojection error with the LH1/LH2 models and their analytic
Jacobians (`lh1/lh2.reproject_axis_grad`), vectorised over the measurements and over a batch of
starting poses. A cycle is warm-started from the previous pose; a fresh start (first pose, or
after tracking was lost) is seeded by triangulating the sensors' mean ray per base station and
trying a set of orientations all at once. Measurements with large residuals are dropped and the
pose re-solved; each pose carries its quality (rms residual, sensors and measurements used,
stations seen, per-station residual) and a status saying why a cycle has no valid pose.

Work is bounded whatever the input: a cycle whose residual is still far above the noise after a
few iterations is given up, every cycle has a time budget, and the expensive seeded starts
are only made while the solver has used less than `budget_ratio` seconds per second of data
(otherwise the cycle is skipped and counted): bad data costs at most a fixed share of real time.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from . import lh1, lh2
from .basestation import BaseStation
from .model import TrackedObject

# The budget of seeded starts counts this thread's CPU time: on a shared machine the wall clock also
# counts the others' work, and a budget on it would drop cycles that a free core solves in time. The
# CPU clock is a system call (slow on a loaded machine), so it is read once per call of solve /
# solve_many; the per-cycle cap against pathological input is on the (cheap) wall clock.
_clock = time.thread_time
_wall = time.perf_counter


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
    # a pose farther from the constant-velocity prediction than max_accel * dt^2 / 2 + jump_margin is
    # physically impossible (a wrong minimum, typically with one station or few sensors): rejected
    max_accel_mps2: float = 200.0
    jump_margin_m: float = 0.02
    give_up_rms_rad: float = 0.05      # still above this after `give_up_iters` iterations: cannot fit
    give_up_iters: int = 5
    cycle_budget_s: float = 0.5        # wall-clock cap of one cycle's solve (against pathological input)
    budget_ratio: float = 0.2          # seeded starts only while solving used < this many s per s of data
    budget_allowance_s: float = 1.0    # ... plus this much
    bad_station_rad: float = 0.02      # a station this far off the pose the others agree on is dropped
    readmit_cycles: int = 10           # ... and taken back after this many cycles in agreement again
    # a (station, axis) sweep missing from a cycle is taken from the cycle before if it is at most this
    # many cycles old (a window that cut a sweep sequence leaves that axis unconstrained otherwise)
    carry_cycles: float = 1.5
    # a dropped station that still disagrees (moved) has its pose solved again from the poses the others give
    # (`CycleSolver._relocate`) over the angles of this many such cycles, and is used again once the new pose
    # fits them to `relocate_rms_rad` (and then `readmit_cycles` more in agreement); 0: never
    relocate_cycles: int = 25
    relocate_rms_rad: float = 0.0015
    # ... and its position known to this (1 sigma, from the fit), else more cycles are gathered, up to
    # relocate_max_cycles (then the latest ones); a pose it had before is taken back when it fits the angles
    # within relocate_known_ratio of the new fit's rms (moved back into place)
    relocate_sigma_m: float = 0.03
    relocate_max_cycles: int = 250
    relocate_known_ratio: float = 2.0


# why a cycle has no valid pose (PoseSolution.status)
OK, TOO_FEW, GAVE_UP, ABOVE_RMS, OVER_BUDGET, JUMP = 0, 1, 2, 3, 4, 5
STATUS_NAMES = {OK: "valid", TOO_FEW: "too few sensors", GAVE_UP: "given up (no fit)",
                ABOVE_RMS: "residual above limit", OVER_BUDGET: "skipped (time budget)",
                JUMP: "impossible jump"}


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
    status: np.ndarray | None = None        # (n,) int, STATUS_NAMES
    station_rms: np.ndarray | None = None   # (n, n_stations) rms residual per station, NaN = not seen
    solve_s: float = 0.0                    # wall-clock seconds spent solving
    solve_cpu_s: float = 0.0                # CPU seconds of it
    # (t, station index, "dropped"|"readmitted"|"relocalised", rms rad: off the others / of the new pose's fit)
    station_events: list = field(default_factory=list)
    # (n,6,6) J^T J of the kept angles at the pose (rotation increment on the left, then translation;
    # zeros where there is no fit): with the rms it gives the pose covariance (see smooth.py)
    jtj: np.ndarray | None = None
    station_poses: list = field(default_factory=list)    # (t, station index, T_world_lh (4,4)) found by relocalising

    def __len__(self) -> int:
        return len(self.t)

    def status_counts(self) -> dict[str, int]:
        if self.status is None:
            return {}
        return {STATUS_NAMES[k]: int(np.sum(self.status == k)) for k in STATUS_NAMES if np.any(self.status == k)}

    def select(self, keep: np.ndarray) -> "PoseSolution":
        """The cycles where `keep` (n,) bool is set."""
        pick = lambda a: None if a is None else a[keep]
        return PoseSolution(self.t[keep], self.T_world_obj[keep], self.valid[keep], self.rms_rad[keep],
                            self.sensors[keep], self.measurements[keep], self.stations[keep],
                            self.rejected[keep], pick(self.status), pick(self.station_rms), self.solve_s,
                            self.solve_cpu_s, list(self.station_events), pick(self.jtj), list(self.station_poses))


def _rotvec_to_R(w: np.ndarray) -> np.ndarray:
    th = np.sqrt(w @ w)
    if th < 1e-12:
        return np.eye(3)
    k = w / th
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * (K @ K)


_EYE3, _EYE6 = np.eye(3), np.eye(6)        # (read only)


def _rotvecs_to_R(W: np.ndarray) -> np.ndarray:
    """Rodrigues for a batch of rotation vectors (k,3) -> (k,3,3)."""
    th = np.sqrt(np.einsum("ki,ki->k", W, W))
    small = th < 1e-12
    k = W / np.where(small, 1.0, th)[:, None]
    K = np.zeros((len(W), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    s, c = np.sin(th)[:, None, None], (1 - np.cos(th))[:, None, None]
    R = _EYE3 + s * K + c * (K @ K)
    R[small] = _EYE3
    return R


def _rms(r: np.ndarray) -> float:
    """rms of a (m,) vector (a dot product: np.mean's dispatch costs more than the sum on a cycle's residuals)."""
    return math.sqrt(float(r @ r) / len(r)) if len(r) else float("nan")


def _norm(v: np.ndarray) -> float:
    return math.sqrt(float(v @ v))


def _n_distinct(a: np.ndarray) -> int:
    """Distinct values of a (m,) array of small non-negative ints (sensors, stations): no sort."""
    return int(np.count_nonzero(np.bincount(a))) if len(a) else 0


def _sorted_median(t: np.ndarray) -> float:
    """np.median of an already sorted (m,) array."""
    n = len(t)
    if n == 0:
        return float("nan")
    return float(t[n // 2]) if n % 2 else float((t[n // 2 - 1] + t[n // 2]) / 2)


class CycleProblem:
    """Angles of one cycle, with the per-measurement station data gathered once."""

    def __init__(self, obj: TrackedObject, stations: list[BaseStation], lh: np.ndarray,
                 sensor: np.ndarray, axis: np.ndarray, angle: np.ndarray, arrays=None):
        self.lh, self.sensor, self.axis, self.angle = lh, sensor, axis, angle
        self.p_obj = obj.points[sensor]
        R, tr, cal, gens = arrays if arrays is not None else station_arrays(stations)
        self.R_lh = R[lh]
        self.t_lh = tr[lh]
        self.cal = cal[lh, axis]       # (m,7)
        gens = gens[lh]
        self.g2 = gens == 2
        self.all_g2 = bool(self.g2.all())

    w: np.ndarray | None = None       # (k,m) weights of a stacked batch (0 = padding), see stack_problems
    # (m,3) world displacement of the object at each measurement's time from the cycle's time (the
    # motion within a cycle, from the velocity of the last poses); None = a still object
    dp: np.ndarray | None = None
    _flat: tuple | None = None        # (k, cal (k*m,7), axis (k*m,), g2 (k*m,), lh2 constants) of the last k evaluated

    def residual_jac(self, R: np.ndarray, t: np.ndarray, jac: bool = True):
        """Wrapped residuals (k,m) and Jacobians (k,m,6) (None if not `jac`) at k poses R (k,3,3), t (k,3).

        Jacobian columns: a rotation increment `d` applied on the left (R <- exp(d) R), then `t`.
        A stacked problem (`stack_problems`) evaluates start i on its own problem i.
        """
        k = len(R)
        bat = self.p_obj.ndim == 3
        m = self.angle.shape[-1]
        q = self.p_obj @ R.transpose(0, 2, 1)           # R p_obj (k,m,3) (matmul: several times einsum's speed here)
        pw = q + t[:, None, :] if self.dp is None else q + t[:, None, :] + self.dp
        p_lh = np.einsum("kmij,kmj->kmi" if bat else "mij,kmj->kmi", self.R_lh, pw) + self.t_lh
        flat = p_lh.reshape(-1, 3)
        if self._flat is None or self._flat[0] != k:         # the same k starts every LM iteration
            cal, axis = np.broadcast_to(self.cal, (k, m, 7)).reshape(-1, 7), np.broadcast_to(self.axis, (k, m)).reshape(-1)
            self._flat = (k, cal, axis, np.broadcast_to(self.g2, (k, m)).reshape(-1),
                          lh2.axis_constants(cal, axis) if self.all_g2 else None)
        _, cal, axis, g2, consts = self._flat
        if self.all_g2:                                      # one model: no masks
            ang, g = lh2.reproject_axis_grad(flat, cal, axis, consts) if jac else (lh2.reproject_axis(flat, cal, axis), None)
        elif not g2.any():
            ang, g = lh1.reproject_axis_grad(flat, cal, axis) if jac else (lh1.reproject_axis(flat, cal, axis), None)
        else:
            ang, g = np.empty(len(flat)), np.empty((len(flat), 3))
            for mask, model in ((g2, lh2), (~g2, lh1)):
                if mask.any():
                    if jac:
                        ang[mask], g[mask] = model.reproject_axis_grad(flat[mask], cal[mask], axis[mask])
                    else:
                        ang[mask] = model.reproject_axis(flat[mask], cal[mask], axis[mask])
        d = ang.reshape(k, m) - self.angle
        r = (d + np.pi) % (2 * np.pi) - np.pi
        if self.w is not None:
            r = r * self.w
        if not jac:
            return r, None
        g_world = np.einsum("kmji,kmj->kmi" if bat else "mji,kmj->kmi", self.R_lh, g.reshape(k, m, 3))
        J = np.empty((k, m, 6))
        J[..., 3:] = g_world
        # q x g_world (np.cross costs more in its argument handling than in the product)
        q0, q1, q2 = q[..., 0], q[..., 1], q[..., 2]
        g0, g1, g2 = g_world[..., 0], g_world[..., 1], g_world[..., 2]
        J[..., 0] = q1 * g2 - q2 * g1
        J[..., 1] = q2 * g0 - q0 * g2
        J[..., 2] = q0 * g1 - q1 * g0
        return r, (J if self.w is None else J * self.w[..., None])

    def count(self) -> np.ndarray | int:
        """Measurements per problem: (k,) for a stacked batch, else m."""
        return len(self.angle) if self.w is None else self.w.sum(axis=1)

    def residual(self, x: np.ndarray) -> np.ndarray:
        """Wrapped residuals (m,) at x = (rotation vector, translation) (6,)."""
        return self.residual_jac(_rotvec_to_R(x[:3])[None], np.asarray(x[3:], float)[None], jac=False)[0][0]

    def predict(self, x: np.ndarray) -> np.ndarray:
        return self.residual(x) + self.angle

    def subset(self, keep: np.ndarray) -> "CycleProblem":
        c = object.__new__(CycleProblem)
        for k in ("lh", "sensor", "axis", "angle", "p_obj", "R_lh", "t_lh", "cal", "g2"):
            setattr(c, k, getattr(self, k)[keep])
        c.all_g2, c.w = self.all_g2, None
        c.dp = None if self.dp is None else self.dp[keep]
        return c


def stack_problems(probs: list[CycleProblem]) -> CycleProblem:
    """One batch of k problems, padded to the longest with zero-weight copies of a measurement.

    Only what `residual_jac` reads is stacked (not `lh`/`sensor`: a batch is solved, never subset)."""
    n = np.array([len(p.angle) for p in probs])
    m = int(n.max())
    # row i of the batch: problem i's measurements, then copies of its first one (weight 0)
    start = np.r_[0, np.cumsum(n)[:-1]]
    col = np.arange(m)
    idx = start[:, None] + np.where(col[None, :] < n[:, None], col[None, :], 0)
    c = object.__new__(CycleProblem)
    for key in ("axis", "angle", "p_obj", "R_lh", "t_lh", "cal", "g2"):
        setattr(c, key, np.concatenate([getattr(p, key) for p in probs])[idx])
    c.lh = c.sensor = None
    c.w = (col[None, :] < n[:, None]).astype(float)
    if any(p.dp is not None for p in probs):
        c.dp = np.zeros((len(probs), m, 3))
        for i, p in enumerate(probs):
            if p.dp is not None:
                c.dp[i, :n[i]] = p.dp
    c.all_g2 = all(p.all_g2 for p in probs)
    return c


def station_arrays(stations: list[BaseStation]):
    """(R_lh_world (k,3,3), t_lh_world (k,3), cal (k,2,7), gen (k,)) of stations; stations without a
    pose get identity. (Contiguous: a cycle gathers its measurements' rows from them.)"""
    T = np.stack([s.T_lh_world if s.T_world_lh is not None else np.eye(4) for s in stations])
    return (np.ascontiguousarray(T[:, :3, :3]), np.ascontiguousarray(T[:, :3, 3]), np.stack([s.cal for s in stations]),
            np.array([s.gen for s in stations]))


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
).as_matrix()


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


def lm_batch(prob: CycleProblem, R: np.ndarray, t: np.ndarray, iters: int, deadline: float = np.inf,
             give_up_rms: float = np.inf, give_up_iters: int = 5):
    """Levenberg-Marquardt from k starts at once: R (k,3,3), t (k,3) -> (R, t, residuals (k,m), iterations,
    Jacobians (k,m,6) at the returned poses).

    Stops when every start has converged (step below 1e-5), after `iters` iterations, at the
    wall-clock `deadline`; a start still above `give_up_rms` after `give_up_iters` iterations stops there.
    `prob` is one problem shared by all starts or a stack of k problems (`stack_problems`).
    """
    R, t = R.copy(), t.copy()
    k, m = len(R), np.maximum(prob.count(), 1)
    r, J = prob.residual_jac(R, t)
    cost = np.einsum("km,km->k", r, r)
    lam = np.full(k, 1e-3)
    done = np.zeros(k, bool)
    it = 0
    eye6 = _EYE6
    for it in range(1, iters + 1):
        Jt = J.transpose(0, 2, 1)
        H = Jt @ J                                      # (batched matmul: several times einsum's speed)
        g = (Jt @ r[..., None])[..., 0]
        A = H + (lam[:, None] * np.diagonal(H, axis1=1, axis2=2) + 1e-12)[:, :, None] * eye6
        step = -np.linalg.solve(A, g[..., None])[..., 0]
        Rn = _rotvecs_to_R(step[:, :3]) @ R
        tn = t + step[:, 3:]
        rn, Jn = prob.residual_jac(Rn, tn)
        cn = np.einsum("km,km->k", rn, rn)
        better = (cn < cost) & ~done
        R[better], t[better], r[better], J[better] = Rn[better], tn[better], rn[better], Jn[better]
        # converged: steps of 10 micrometres / microradians (far below the sensor noise), or a cost that
        # no longer moves
        small = np.einsum("ki,ki->k", step, step) < 1e-10          # |step| < 1e-5
        done |= small | (better & (cost - cn <= 1e-4 * cost))
        cost[better] = cn[better]
        lam = np.minimum(np.maximum(np.where(better, lam * 0.3, lam * 10.0), 1e-9), 1e9)
        if it == give_up_iters:
            done |= np.sqrt(cost / m) > give_up_rms      # far above the noise: this start cannot fit
        if done.all() or _wall() > deadline:
            break
    return R, t, r, it, J


def _x(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    return np.r_[Rotation.from_matrix(R).as_rotvec(), t]


@dataclass
class CycleFit:
    R: np.ndarray | None
    t: np.ndarray | None
    res: np.ndarray | None          # residuals of the kept measurements
    keep: np.ndarray                # (m,) bool
    status: int
    rms: float = float("nan")       # of `res` (when the fit went that far)
    sensors: int = -1               # distinct sensors kept (-1: not counted)
    jac: np.ndarray | None = None   # (m_kept,6) Jacobian of `res` at (R, t) (see CycleProblem.residual_jac)


def fit_cycle(prob: CycleProblem, stations: list[BaseStation], cfg: SolverConfig,
              prior: tuple[np.ndarray, np.ndarray] | None = None, allow_seed: bool = True,
              deadline: float = np.inf, warm: tuple | None = None,
              expect: tuple[np.ndarray, float] | None = None, reseed: bool = True) -> CycleFit:
    """One cycle's pose from a warm start (`prior` (R, t)) or, failing that, from seeds.

    With `reseed` False (the prior is a moment old), a warm start that fails is not followed by
    seeds: the cycle is invalid, and the seeds wait until tracking has been lost for a while.

    `warm` (R, t, residuals (1,m), Jacobians (1,m,6)): the result of a warm start already run (a batch of cycles).
    `expect` (position (3,), bound m): where the object can be; a pose farther away is not valid.
    """
    m = len(prob.angle)
    keep = np.ones(m, bool)
    n_sensors = _n_distinct(prob.sensor)
    if m < cfg.min_measurements or n_sensors < cfg.min_sensors:
        return CycleFit(None, None, None, keep, TOO_FEW)
    R = t = jac = None
    gu = dict(give_up_rms=cfg.give_up_rms_rad, give_up_iters=cfg.give_up_iters, deadline=deadline)
    if prior is not None:
        Rw, tw, r, J = (warm[0][None], warm[1][None], warm[2], warm[3]) if warm is not None else \
            _pick(lm_batch(prob, prior[0][None], prior[1][None], 20, **gu))
        rms = _rms(r[0])
        near = _norm(tw[0] - prior[1]) <= cfg.max_jump_m if expect is None else \
            _norm(tw[0] - expect[0]) <= expect[1]
        if near and rms <= (4 * cfg.max_rms_rad if reseed else cfg.give_up_rms_rad):
            R, t, r = Rw[0], tw[0], r[:1]            # (outliers are dealt with below)
            jac = J[0]
        elif not reseed:
            return CycleFit(Rw[0], tw[0], r[0], keep, ABOVE_RMS if near else JUMP)
    if R is None:
        if not allow_seed:
            return CycleFit(None, None, None, keep, OVER_BUDGET)
        p0 = seed_position(prob, stations)
        n = len(_ORIENTATION_SEEDS)
        Rs, ts, r, _, _ = lm_batch(prob, _ORIENTATION_SEEDS, np.tile(p0, (n, 1)), 8, **gu)
        best = int(np.argmin(np.einsum("km,km->k", r, r)))
        Rs, ts, r, _, J = lm_batch(prob, Rs[best:best + 1], ts[best:best + 1], 40, **gu)
        R, t, r, jac = Rs[0], ts[0], r[:1], J[0]
        if _rms(r[0]) > cfg.give_up_rms_rad:
            return CycleFit(R, t, r[0], keep, GAVE_UP)
    sub = prob
    res = r[0] if r.ndim == 2 and len(r) == 1 else sub.residual_jac(R[None], t[None], jac=False)[0][0]
    rejected = False
    for _ in range(cfg.max_outlier_rounds):
        a = np.abs(res)
        if a.max() <= cfg.outlier_rad:
            break                                   # the common case: nothing to reject, no median needed
        bad = a > max(cfg.outlier_rad, 4 * 1.4826 * np.median(a))
        if not bad.any() or keep.sum() - bad.sum() < cfg.min_measurements or _wall() > deadline:
            break
        idx = np.flatnonzero(keep)
        keep[idx[bad]] = False
        rejected = True
        sub = prob.subset(keep)
        Rs, ts, r, _, J = lm_batch(sub, R[None], t[None], 20, deadline=deadline)
        R, t, res, jac = Rs[0], ts[0], r[0], J[0]
    rms = _rms(res)
    if rejected:
        n_sensors = _n_distinct(prob.sensor[keep])
    ok = rms <= cfg.max_rms_rad and n_sensors >= cfg.min_sensors
    status = JUMP if ok and expect is not None and _norm(t - expect[0]) > expect[1] else OK if ok else ABOVE_RMS
    return CycleFit(R, t, res, keep, status, rms, n_sensors, jac)


def _station_sigma(f: CycleFit) -> float:
    """Standard deviation (m, largest direction) of a relocalised station's position (`CycleSolver._relocate`)
    from its fit f of the swapped problem (R, t = T_lh_virtual; position -R^T t), rms-based."""
    H = f.jac.T @ f.jac
    n = max(int(f.keep.sum()), 7)
    cov = np.linalg.inv(H + 1e-12 * np.eye(6)) * f.rms ** 2 * n / (n - 6)
    tx = np.array([[0, -f.t[2], f.t[1]], [f.t[2], 0, -f.t[0]], [-f.t[1], f.t[0], 0]])
    A = np.hstack([-f.R.T @ tx, -f.R.T])
    return float(np.sqrt(np.linalg.eigvalsh(A @ cov @ A.T).max()))


def _pick(out: tuple) -> tuple:
    """(R, t, residuals, Jacobians) of an `lm_batch` result."""
    return out[0], out[1], out[2], out[4]


def solve_cycle(prob: CycleProblem, stations: list[BaseStation], cfg: SolverConfig,
                x_prior: np.ndarray | None = None):
    """Solve one cycle. Returns (x (6,) rotvec+t or None, residuals, keep mask)."""
    prior = None if x_prior is None else (_rotvec_to_R(x_prior[:3]), np.asarray(x_prior[3:], float))
    f = fit_cycle(prob, stations, cfg, prior)
    if f.R is None:
        return None, None, f.keep
    return _x(f.R, f.t), f.res, f.keep


def cycle_bounds(t: np.ndarray, cycle_s: float, t0: float | None = None) -> np.ndarray:
    """Start indices of consecutive windows of `cycle_s` over sorted times `t`, counted from `t0` (default
    t[0]; a recording solved in parts keeps its first time as the origin of every part)."""
    if len(t) == 0:
        return np.zeros(0, int)
    k = np.floor((t - (t[0] if t0 is None else t0)) / cycle_s).astype(np.int64)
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
    status: int = OK
    station_rms: np.ndarray = field(default_factory=lambda: np.zeros(0))
    jtj: np.ndarray | None = None       # (6,6), see PoseSolution.jtj


class CycleSolver:
    """Solves consecutive cycles, warm-starting each from the last valid pose (state for live use).

    Keeps the CPU time spent (`spent_s`) against the data time seen, so seeded starts stop when
    the solver falls behind `budget_ratio` of real time.
    """

    def __init__(self, obj: TrackedObject, stations: list[BaseStation], cfg: SolverConfig | None = None):
        self.obj, self.stations, self.cfg = obj, list(stations), cfg or SolverConfig()
        self._given = list(stations)
        self.R_prev: np.ndarray | None = None
        self.t_vec_prev: np.ndarray | None = None
        self.t_prev = -np.inf
        self.t_first: float | None = None
        self.spent_s = 0.0
        self.arrays = station_arrays(stations)
        self.use_station = np.ones(len(stations), bool)   # stations left out from the start
        # stations whose pose disagrees with the others (moved since calibration): index -> cycles
        # in agreement since; their angles are only used to check whether they agree again
        self.dropped: dict[int, int] = {}
        self.events: list[tuple[float, int, str, float]] = []
        self.relocated: list[tuple[float, int, np.ndarray]] = []     # (t, station, T_world_lh) (see _relocate)
        self._seen_off: dict[int, list] = {}    # dropped station -> its angles in world terms (see _relocate)
        self._reloc_from: dict[int, np.ndarray] = {}    # dropped station -> T_world_lh of its last try
        self._reloc_wait: dict[int, list] = {}          # dropped station -> [cycles between tries, since the last]
        self.t_prev2, self.p_prev2 = -np.inf, None      # the valid pose before the last one (velocity)
        self._last = None                                # the last cycle's hits (see _carry)

    def _velocity(self, t_c: float) -> np.ndarray | None:
        """World velocity (3,) of the object from the last two valid poses, if they are recent."""
        if self.p_prev2 is None or not (0 < self.t_prev - self.t_prev2 < 0.1) or t_c - self.t_prev > 0.1:
            return None
        return (self.t_vec_prev - self.p_prev2) / (self.t_prev - self.t_prev2)

    def _expect(self, t_c: float) -> tuple[np.ndarray, float] | None:
        """Constant-velocity prediction of the position at t_c and how far a real object can be from it."""
        if self.t_vec_prev is None or t_c - self.t_prev >= self.cfg.reseed_after_s:
            return None
        dt = t_c - self.t_prev
        v = self._velocity(t_c)
        v = np.zeros(3) if v is None else v
        return self.t_vec_prev + v * dt, 0.5 * self.cfg.max_accel_mps2 * dt * dt + self.cfg.jump_margin_m

    @property
    def x_prev(self) -> np.ndarray | None:
        return None if self.R_prev is None else _x(self.R_prev, self.t_vec_prev)

    def filter(self, t, lh, sensor, axis, angle):
        """Sorted arrays without unknown sensors, non-finite angles or stations without a pose."""
        order = np.argsort(t, kind="stable")
        t, lh, sensor, axis, angle = (np.asarray(a)[order] for a in (t, lh, sensor, axis, angle))
        ok = (sensor >= 0) & (sensor < self.obj.sensor_count) & np.isfinite(angle) & (lh >= 0) & (lh < len(self.stations))
        ok &= (axis == 0) | (axis == 1)         # a bit-flipped sweep plane would index past the 2 axes
        if len(lh):
            has_pose = np.array([s.T_world_lh is not None for s in self.stations] + [False])
            ok &= has_pose[np.where(ok, lh, -1).astype(int)]
        return t[ok], lh[ok].astype(int), sensor[ok].astype(int), axis[ok].astype(int), angle[ok]

    def _station_rms(self, prob: CycleProblem, f: CycleFit) -> np.ndarray:
        """rms residual per station (n_stations,) of the measurements the fit kept; NaN = not used."""
        out = np.full(len(self.stations), np.nan)
        if f.R is None or f.res is None or not len(f.res):
            return out
        lh = prob.lh[f.keep]
        n = np.bincount(lh, minlength=len(out))
        ss = np.bincount(lh, weights=f.res ** 2, minlength=len(out))
        seen = n > 0
        out[seen] = np.sqrt(ss[seen] / n[seen])
        return out

    def _carry(self, t, lh, sensor, axis, angle):
        """This cycle's hits plus the last cycle's of the (station, axis) sweeps this one lacks."""
        pair = lh * 2 + axis
        prev = self._last
        self._last = (t, lh, sensor, axis, angle, pair)
        if prev is None or not len(t):
            return t, lh, sensor, axis, angle
        t0 = float(t.min())
        present = np.zeros(2 * len(self.stations), bool)       # (a table, not np.isin: per cycle)
        present[pair] = True
        old = ~present[prev[5]] & (prev[0] >= t0 - self.cfg.carry_cycles * self.cfg.cycle_s)
        if not old.any():
            return t, lh, sensor, axis, angle
        return tuple(np.concatenate([p[old], a]) for p, a in zip(prev[:5], (t, lh, sensor, axis, angle)))

    def _prepare(self, t, lh, sensor, axis, angle) -> tuple[float, CycleProblem]:
        t_c = _sorted_median(t)
        if self.t_first is None and np.isfinite(t_c):
            self.t_first = t_c
        if len(lh) and not self.use_station.all():
            use = self.use_station[lh]
            t, lh, sensor, axis, angle = t[use], lh[use], sensor[use], axis[use], angle[use]
        if self.cfg.carry_cycles > 0:
            t, lh, sensor, axis, angle = self._carry(t, lh, sensor, axis, angle)
        # a sensor seen twice on one axis in a window (window straddles two turns): keep the last
        key = (lh * 64 + sensor) * 2 + axis
        if len(key) and np.bincount(key).max() > 1:
            _, last = np.unique(key[::-1], return_index=True)
            pick = np.sort(len(key) - 1 - last)
            t, lh, sensor, axis, angle = t[pick], lh[pick], sensor[pick], axis[pick], angle[pick]
        prob = CycleProblem(self.obj, self.stations, lh, sensor, axis, angle, self.arrays)
        v = self._velocity(t_c)
        if v is not None:
            prob.dp = v * (t - t_c)[:, None]
        return t_c, prob

    def _split(self, prob: CycleProblem) -> tuple[CycleProblem, CycleProblem | None]:
        """(angles of the stations in use, angles of the dropped stations or None)."""
        if not self.dropped:
            return prob, None
        out = np.isin(prob.lh, list(self.dropped))
        if not out.any():
            return prob, None
        return prob.subset(~out), prob.subset(out)

    def _drop_one(self, prob: CycleProblem, t_c: float, prior, deadline: float):
        """A fit without the one station that contradicts the others, or None if there is no such single one.

        Needs two stations left to agree on the pose (with two in all, either could be the wrong one).
        """
        sts = np.unique(prob.lh)
        if len(sts) < 3:
            return None
        found = []
        for k in sts:
            sub = prob.subset(prob.lh != k)
            g = fit_cycle(sub, self.stations, self.cfg, prior, True, deadline)
            if g.status != OK:
                continue
            rk = prob.subset(prob.lh == k).residual_jac(g.R[None], g.t[None], jac=False)[0][0]
            off = float(np.median(np.abs(rk)))
            if off > self.cfg.bad_station_rad:
                found.append((int(k), g, sub, off))
        if len(found) != 1:
            return None
        k, g, sub, off = found[0]
        self.dropped[k] = 0
        self.events.append((t_c, k, "dropped", off))
        return g, sub

    def _check_dropped(self, aside: CycleProblem | None, R, t, t_c: float, n_others: int) -> None:
        """Take back a dropped station once its angles agree with the poses of the others again; one that
        goes on disagreeing while `n_others` >= 2 stations fix the pose is relocalised (`_relocate`)."""
        if aside is None:
            return
        aside.R_lh, aside.t_lh = self.arrays[0][aside.lh], self.arrays[1][aside.lh]    # (a pose relocalised since)
        r = aside.residual_jac(R[None], t[None], jac=False)[0][0]
        for k in np.unique(aside.lh):
            mine = aside.lh == k
            off = float(np.median(np.abs(r[mine])))
            self.dropped[int(k)] = self.dropped[int(k)] + 1 if off < self.cfg.max_rms_rad else 0
            if self.dropped[int(k)] >= self.cfg.readmit_cycles:
                del self.dropped[int(k)]
                self._seen_off.pop(int(k), None)
                self.events.append((t_c, int(k), "readmitted", off))
            elif off >= self.cfg.max_rms_rad and self.cfg.relocate_cycles > 0 and n_others >= 2:
                sub = aside.subset(mine)
                pw = sub.p_obj @ R.T + t + (0 if sub.dp is None else sub.dp)
                seen = self._seen_off.setdefault(int(k), [])
                seen.append((pw, sub.axis, sub.angle))
                if len(seen) > self.cfg.relocate_max_cycles:     # (no try while behind budget: bounded all the same)
                    del seen[0]
                wait = self._reloc_wait.setdefault(int(k), [self.cfg.relocate_cycles, 0])
                wait[1] += 1
                if len(seen) >= self.cfg.relocate_cycles and wait[1] >= wait[0] and self._within_budget(t_c):
                    wait[1] = 0
                    self._relocate(int(k), t_c)

    def _relocate(self, k: int, t_c: float) -> None:
        """Solve station k's pose again from its angles of the last cycles seen while dropped, at the object
        poses the other stations gave: the object-pose problem with the roles swapped (the hits' world
        points as one rigid "object" seen by station k at the identity; its pose is T_lh_world). A pose the
        station had before (the calibration's, an earlier relocalisation's) that fits the angles within
        `relocate_known_ratio` of the new fit's rms is taken instead (moved back: a pose from a few cycles of
        one object is less well determined than a calibration; a move of a centimetre or more misses by ten
        times the noise). The station is readmitted as usual once later cycles agree with its new pose.
        Nothing fits: the older half of the angles is let go, the next cycles tried with the rest; a fit that
        leaves the position uncertain (`relocate_sigma_m`, a still object) waits for more cycles."""
        from dataclasses import replace
        from scanmap.geometry import invert
        seen = self._seen_off[k]
        pw = np.concatenate([s[0] for s in seen])
        axis, angle = np.concatenate([s[1] for s in seen]), np.concatenate([s[2] for s in seen])
        c = pw.mean(axis=0)                 # the object's origin at the points' centre (seed_position's guess)
        obj = TrackedObject("station", "", pw - c, np.zeros_like(pw), np.eye(4))
        st = BaseStation(0, self.stations[k].channel, 0, np.eye(4), self.stations[k].cal, self.stations[k].gen)
        prob = CycleProblem(obj, [st], np.zeros(len(pw), int), np.arange(len(pw)), axis, angle)

        def virtual(T_world_lh):            # (R, t) of the "object" for station pose T_world_lh
            T = invert(T_world_lh)
            return T[:3, :3], T[:3, :3] @ c + T[:3, 3]
        # (from the last try's pose: seeds cost ~50 ms on a thousand angles)
        f = fit_cycle(prob, [st], self.cfg, virtual(self._reloc_from.get(k, self.stations[k].T_world_lh)), True,
                      _wall() + self.cfg.cycle_budget_s)
        if f.R is not None and f.status != GAVE_UP:
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = f.R, f.t - f.R @ c
            self._reloc_from[k] = invert(T)
        if f.status != OK or not f.rms <= self.cfg.relocate_rms_rad or f.keep.mean() < 0.8:
            # (moving, or not a rigid station's light: the next cycles tried, each time twice as many later)
            del seen[:len(seen) // 2]
            self._reloc_wait[k][0] = min(2 * self._reloc_wait[k][0], 16 * self.cfg.relocate_cycles)
            return
        known = [T for kk, T in self._known_poses() if kk == k]
        fits = [_rms(prob.residual_jac(*(a[None] for a in virtual(T)), jac=False)[0][0]) for T in known]
        good = [i for i, r in enumerate(fits) if r <= self.cfg.relocate_known_ratio * f.rms]
        if good:
            T_new, rms = known[good[0]], fits[good[0]]
        elif _station_sigma(f) > self.cfg.relocate_sigma_m:
            if len(seen) >= self.cfg.relocate_max_cycles:      # (a sliding window of the latest cycles)
                del seen[:self.cfg.relocate_cycles // 2]
            self._reloc_wait[k][0] = min(2 * self._reloc_wait[k][0], 16 * self.cfg.relocate_cycles)
            return
        else:
            T_new, rms = self._reloc_from[k], f.rms
        self.stations[k] = replace(self.stations[k], T_world_lh=T_new)
        self.arrays = station_arrays(self.stations)
        self.dropped[k] = 0
        del self._seen_off[k]
        self._reloc_from.pop(k, None)
        self._reloc_wait.pop(k, None)
        self.events.append((t_c, k, "relocalised", rms))
        self.relocated.append((t_c, k, T_new))

    def _within_budget(self, t_c: float) -> bool:
        """Solving has used less than its share of the data's time so far (seeds and relocalising allowed)."""
        return self.spent_s < self.cfg.budget_allowance_s + self.cfg.budget_ratio * (t_c - (self.t_first or t_c))

    def _known_poses(self) -> list[tuple[int, np.ndarray]]:
        """(station, T_world_lh) of the poses the stations have had, first the ones given, then relocalised."""
        return [(i, b.T_world_lh) for i, b in enumerate(self._given) if b.T_world_lh is not None] + \
            [(k, T) for _, k, T in self.relocated]

    def _fit(self, t_c: float, full: CycleProblem, warm=None, warm_key=None) -> CycleResult:
        deadline = _wall() + self.cfg.cycle_budget_s
        if self.relocated:                  # (a cycle prepared before its station was relocalised)
            full.R_lh, full.t_lh = self.arrays[0][full.lh], self.arrays[1][full.lh]
        prob, aside = self._split(full)
        if warm_key != frozenset(self.dropped):
            warm = None                 # the batch was solved with another set of stations
        recent = t_c - self.t_prev < self.cfg.reseed_after_s
        allow_seed = self._within_budget(t_c)
        # behind budget: a warm start from an older pose is still cheap, a seed is not
        prior = (self.R_prev, self.t_vec_prev) if self.R_prev is not None and (recent or not allow_seed) else None
        expect = self._expect(t_c)
        # a warm start that fails a moment after a valid pose (a reflection, a cycle of few sensors) is
        # not worth 32 seeds, which on such a cycle find wrong minima as often as right ones
        fresh = t_c - self.t_prev < 0.5 * self.cfg.reseed_after_s
        f = fit_cycle(prob, self.stations, self.cfg, prior, allow_seed, deadline, warm if prior is not None else None,
                      expect, reseed=not fresh)
        if f.status in (GAVE_UP, ABOVE_RMS) and allow_seed:
            alt = self._drop_one(prob, t_c, prior, deadline)
            if alt is not None:
                f, prob = alt
                aside = None
        st_rms = self._station_rms(prob, f)
        if f.status == OK:
            self._check_dropped(aside, f.R, f.t, t_c, int(np.isfinite(st_rms).sum()))
        if f.R is None or f.status == GAVE_UP:
            return CycleResult(t_c, np.eye(4), False, float("nan"), 0, 0, 0, 0, f.status, st_rms)
        rms = f.rms if f.rms == f.rms else _rms(f.res)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = f.R, f.t
        valid = f.status == OK
        if valid:
            if self.t_vec_prev is not None:
                self.t_prev2, self.p_prev2 = self.t_prev, self.t_vec_prev
            self.R_prev, self.t_vec_prev, self.t_prev = f.R, f.t, t_c
        keep = f.keep
        n_kept = int(np.count_nonzero(keep))
        n_sensors = f.sensors if f.sensors >= 0 else _n_distinct(prob.sensor[keep])
        n_st = _n_distinct(prob.lh if n_kept == len(keep) else prob.lh[keep])
        jtj = None if f.jac is None else f.jac.T @ f.jac
        return CycleResult(t_c, T, valid, rms, n_sensors, n_kept, n_st, len(keep) - n_kept, f.status, st_rms, jtj)

    def solve(self, t, lh, sensor, axis, angle) -> CycleResult:
        """One cycle's (already filtered) measurements -> pose and quality."""
        c0 = _clock()
        r = self._fit(*self._prepare(t, lh, sensor, axis, angle))
        self.spent_s += _clock() - c0
        return r

    def solve_many(self, cycles: list[tuple]) -> list[CycleResult]:
        """Consecutive cycles (each a (t, lh, sensor, axis, angle) tuple, filtered), in order.

        All cycles are first warm-started together, as one batch from the last valid pose; a cycle
        whose batch result does not hold goes the single-cycle way (warm start from the pose just
        before it, else seeds). The results are those of `solve` on each in turn, at a fraction of
        the per-cycle overhead. (`solve_devices` batches the cycles of several devices at once.)
        """
        c0 = _clock()
        chunk = self.begin_many(cycles)
        warm = warm_start([chunk])[0]
        return self.finish_many(chunk, warm, c0)[0]

    def begin_many(self, cycles: list[tuple]) -> "WarmChunk":
        """The cycles prepared, and those of them to be warm-started in a batch (see `warm_start`)."""
        preps = [self._prepare(*c) for c in cycles]
        chunk = WarmChunk(self, preps, frozenset(self.dropped))
        if self.R_prev is not None and len(preps) > 1:
            used = [self._split(p)[0] for _, p in preps]
            idx = [i for i, (t_c, p) in enumerate(preps) if len(used[i].angle) >= self.cfg.min_measurements
                   and t_c - self.t_prev < self.cfg.reseed_after_s]
            if len(idx) > 1:
                chunk.idx, chunk.probs = idx, [used[i] for i in idx]
                # each cycle starts where the last two valid poses say the object is by then
                chunk.t0 = np.stack([self._expect(preps[i][0])[0] for i in idx])
        return chunk

    def finish_many(self, chunk: "WarmChunk", warm: dict, c0: float) -> tuple[list[CycleResult], float]:
        """Solve the prepared cycles in order with their batch results `warm` (index -> (R, t, residuals)).
        `c0`: the CPU clock this chunk's cost is counted from. Returns (results, the CPU clock at the end)."""
        out = []
        for i, (t_c, p) in enumerate(chunk.preps):
            out.append(self._fit(t_c, p, warm.get(i), chunk.key))
            now = _clock()                      # the budget of the next cycle's seeding sees this one's cost
            self.spent_s += now - c0
            c0 = now
        return out, c0


@dataclass
class WarmChunk:
    """A solver's prepared cycles (`preps`: (t_c, problem)) and which of them join a warm batch."""
    solver: CycleSolver
    preps: list
    key: frozenset                          # the dropped stations the batch was solved without
    idx: list = field(default_factory=list)         # indices into preps
    probs: list = field(default_factory=list)       # their problems (the stations in use)
    t0: np.ndarray | None = None                    # (k,3) start positions


def warm_start(chunks: list[WarmChunk]) -> list[dict]:
    """One LM batch over the warm-started cycles of all `chunks` (several devices at once: the numpy
    calls per iteration are the cost, not the batch size). Each start runs on its own problem from its
    solver's last valid pose, so a cycle's result does not depend on what else is in the batch (up to
    the shared wall-clock deadline). Returns per chunk {cycle index: (R (3,3), t (3,), residuals (1,m),
    Jacobians (1,m,6))}."""
    out = [dict() for _ in chunks]
    groups: dict[tuple, list[int]] = {}
    for j, c in enumerate(chunks):
        if c.idx:
            cfg = c.solver.cfg
            groups.setdefault((cfg.give_up_rms_rad, cfg.give_up_iters, cfg.cycle_budget_s), []).append(j)
    for (give_up_rms, give_up_iters, cap), js in groups.items():
        w0 = _wall()
        probs = [p for j in js for p in chunks[j].probs]
        R0 = np.concatenate([np.repeat(chunks[j].solver.R_prev[None], len(chunks[j].idx), 0) for j in js])
        t0 = np.concatenate([chunks[j].t0 for j in js])
        Rs, ts, r, _, J = lm_batch(stack_problems(probs), R0, t0, 20, w0 + cap * len(probs), give_up_rms, give_up_iters)
        a = 0
        for j in js:
            for i, p in zip(chunks[j].idx, chunks[j].probs):
                out[j][i] = (Rs[a], ts[a], r[a:a + 1, :len(p.angle)], J[a:a + 1, :len(p.angle)])
                a += 1
    return out


WARM_CHUNK = 8      # cycles warm-started together (solve_devices); a recording solved in parts cuts at multiples


def short_recording_cfg(cfg: SolverConfig | None, t: np.ndarray) -> SolverConfig:
    """`cfg` for data at times `t` (m,): a short recording gets at most half its span as the allowance of seeds."""
    cfg = cfg or SolverConfig()
    span = float(np.ptp(t)) if len(t) else 0.0
    if cfg.budget_allowance_s > 0.5 * span:
        # (the fixed allowance would be most of the bound on a short recording's time)
        from dataclasses import replace
        cfg = replace(cfg, budget_allowance_s=0.5 * span)
    return cfg


def _empty_solution(n: int, n_stations: int) -> PoseSolution:
    return PoseSolution(np.zeros(n), np.tile(np.eye(4), (n, 1, 1)), np.zeros(n, bool), np.full(n, np.nan),
                        np.zeros(n, int), np.zeros(n, int), np.zeros(n, int), np.zeros(n, int),
                        np.zeros(n, int), np.full((n, n_stations), np.nan), jtj=np.zeros((n, 6, 6)))


def consume_concat(parts: list) -> np.ndarray:
    """np.concatenate(parts), emptying the list as it copies: the peak is the result and one part, not both
    whole (when the list is the only holder of its arrays)."""
    if len(parts) == 1:
        return parts.pop()
    out = np.empty((sum(len(a) for a in parts),) + parts[0].shape[1:], parts[0].dtype)
    k = 0
    while parts:
        a = parts.pop(0)
        out[k:k + len(a)] = a
        k += len(a)
    return out


def concat_solutions(parts: list[PoseSolution], consume: bool = False) -> PoseSolution:
    """One solution of consecutive parts' (a recording solved part by part by one CycleSolver: its station
    events are the last part's, which holds them all); times and CPU summed. With `consume`, each part's
    arrays are dropped (set to None) as they are copied (`consume_concat`: memory of a long recording)."""
    if len(parts) == 1:
        return parts[0]

    def cat(k):
        if any(getattr(p, k) is None for p in parts):
            return None
        col = [getattr(p, k) for p in parts]
        if not consume:
            return np.concatenate(col)
        for p in parts:
            setattr(p, k, None)
        return consume_concat(col)
    keys = ("t", "T_world_obj", "valid", "rms_rad", "sensors", "measurements", "stations", "rejected", "status",
            "station_rms")
    solve_s, cpu_s, events = sum(p.solve_s for p in parts), sum(p.solve_cpu_s for p in parts), parts[-1].station_events
    poses = list(parts[-1].station_poses)
    return PoseSolution(*(cat(k) for k in keys), solve_s, cpu_s, list(events), cat("jtj"), poses)


def _store(out: PoseSolution, i: int, r: CycleResult) -> None:
    out.t[i], out.T_world_obj[i], out.valid[i], out.rms_rad[i] = r.t, r.T_world_obj, r.valid, r.rms_rad
    out.sensors[i], out.measurements[i], out.stations[i], out.rejected[i] = r.sensors, r.measurements, r.stations, r.rejected
    out.status[i], out.station_rms[i] = r.status, r.station_rms
    if r.jtj is not None:
        out.jtj[i] = r.jtj


def solve_measurements(obj: TrackedObject, stations: list[BaseStation], t: np.ndarray, lh: np.ndarray,
                       sensor: np.ndarray, axis: np.ndarray, angle: np.ndarray,
                       cfg: SolverConfig | None = None, progress=None,
                       solver: CycleSolver | None = None, chunk: int = WARM_CHUNK) -> PoseSolution:
    """Poses per cycle from angle measurements (all (m,) arrays; `lh` indexes `stations`).

    Cycles are warm-started `chunk` at a time (`CycleSolver.solve_many`).
    `progress(done_s, total_s, wall_s)` is called about once a second of wall-clock time.
    """
    cs = solver or CycleSolver(obj, stations, short_recording_cfg(cfg, t))
    prog = None if progress is None else (lambda k, a, b, w: progress(a, b, w))
    return solve_devices([(cs, (t, lh, sensor, axis, angle))], prog, chunk)[0]


def solve_devices(jobs: list[tuple[CycleSolver, tuple]], progress=None, chunk: int = WARM_CHUNK,
                  origins: list[float | None] | None = None) -> list[PoseSolution]:
    """Poses of several devices over the same span: `jobs` = [(solver, (t, lh, sensor, axis, angle))].

    Each device's cycles are solved in order by its own solver, `chunk` at a time, exactly as
    `solve_measurements` does for one; the warm starts of the devices' chunks share one LM batch.
    A device's `solve_s`/`solve_cpu_s` is its own cycles' time plus its share of the batches.
    `progress(job index, done_s, total_s, wall_s)` is called about once a second of wall-clock time.
    `origins`: per job, the time the cycles are counted from (None: its first measurement).
    """
    data, outs = [], []
    for k, (cs, meas) in enumerate(jobs):
        t, lh, sensor, axis, angle = cs.filter(*meas)
        starts = cycle_bounds(t, cs.cfg.cycle_s, origins[k] if origins else None)
        data.append((t, lh, sensor, axis, angle, starts, np.r_[starts[1:], len(t)]))
        outs.append(_empty_solution(len(starts), len(cs.stations)))
    wall, cpu = np.zeros(len(jobs)), np.zeros(len(jobs))
    w_last = time.perf_counter()
    w_start = w_last
    n_max = max((len(d[5]) for d in data), default=0)
    for c0 in range(0, n_max, chunk):
        live = [k for k, d in enumerate(data) if c0 < len(d[5])]
        # (the CPU clock is a system call, slow on a loaded machine: read it as seldom as the budget allows)
        t_c, w_c = _clock(), _wall()
        chunks = [jobs[k][0].begin_many(_cycles(data[k], c0, chunk)) for k in live]
        warm = warm_start(chunks)
        share = np.array([max(len(c.idx), 1e-9) for c in chunks])
        share = share / share.sum()
        now, w_now = _clock(), _wall()
        dc, dw = now - t_c, w_now - w_c
        for j, k in enumerate(live):
            cs = jobs[k][0]
            spent0 = cs.spent_s
            cs.spent_s += dc * share[j]
            res, now = cs.finish_many(chunks[j], warm[j], now)
            for i, r in enumerate(res):
                _store(outs[k], c0 + i, r)
            cpu[k] += cs.spent_s - spent0
            w_end = _wall()
            wall[k] += dw * share[j] + w_end - w_now
            w_now = w_end
        if progress is not None and time.perf_counter() - w_last > 1.0:
            w_last = time.perf_counter()
            for k in live:
                t, starts = data[k][0], data[k][5]
                progress(k, float(t[starts[min(c0 + chunk, len(starts)) - 1]] - t[0]), float(t[-1] - t[0]),
                         w_last - w_start)
    for k, (cs, _) in enumerate(jobs):
        outs[k].solve_s, outs[k].solve_cpu_s = float(wall[k]), float(cpu[k])
        outs[k].station_events, outs[k].station_poses = list(cs.events), list(cs.relocated)
    return outs


def _cycles(d: tuple, c0: int, chunk: int) -> list[tuple]:
    """Cycles c0 .. c0 + chunk of a device's filtered arrays and cycle bounds `d`."""
    t, lh, sensor, axis, angle, starts, ends = d
    return [(t[a:b], lh[a:b], sensor[a:b], axis[a:b], angle[a:b])
            for a, b in zip(starts[c0:c0 + chunk], ends[c0:c0 + chunk])]
