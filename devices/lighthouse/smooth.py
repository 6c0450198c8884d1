"""Gyro-fused smoothing of the light poses of a recording solved after the fact.

One cycle's light fix pins the sensors' centroid well but its orientation loosely (Index
controllers: ~1-2 deg rms per cycle, which the 10-12 cm lever to the pose origin turns into
mm). The gyro measures the rotation between cycles to ~0.01 deg. The orientations of all valid
cycles are therefore estimated together, as a least-squares chain on SO(3):

    sum_i |log(R_i R_i_light^T)|^2_{Sigma_i^-1}  +  sum_i |log(R_i+1 (R_i dR_i exp(-b dt_i))^T)|^2_{Q_i^-1}

with Sigma_i the orientation covariance of the cycle's fit (sigma^2 (J^T J)^-1, rms-based sigma),
dR_i the integrated body-frame gyro between the cycle times, b a constant residual gyro bias
(estimated with the chain), and Q_i the gyro's angle random walk over dt_i plus a scale-error term
proportional to the angle turned. Gauss-Newton on a block-tridiagonal sparse system, with Huber
weights on the light terms (a cycle whose orientation the gyro chain contradicts counts less).
The position of each cycle then moves by its fit's conditional shift Sigma_tr Sigma_rr^-1 delta_i:
the translation that best explains the same angles under the new orientation (first order), so the
well-fixed sensor centroid stays where the light put it.

The gyro comes scaled for the range its device reports (imu.gyro_lsb_rad); the light checks it
(`gyro_range_factor`) and rescales a gyro read at another range. Where light and gyro still
disagree after the fusion (the corrections, or the gyro links' residuals, far above their sigmas:
a gyro in the wrong frame, at the wrong scale, on another clock), the fusion is refused and the
light-only poses are kept, with the reason in `Smoothed.refused`.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from .solver import PoseSolution


@dataclass
class SmoothConfig:
    gyro_arw: float = 3e-4          # rad/sqrt(s): angle random walk (with margin for vibration, timing)
    gyro_scale: float = 0.01        # relative error of the gyro's angle (scale, misalignment, axis model)
    max_gap_s: float = 0.25         # no gyro link across a gap between valid cycles longer than this
    min_sigma_rad: float = 3e-4     # floor of a cycle's angle noise (a fit of few angles can have rms ~0)
    huber: float = 3.0              # light terms beyond this many sigma are down-weighted
    iterations: int = 4             # (converged after 3 on the shared recordings)
    fit_range: bool = True          # find the gyro's range mode from the light (gyro_range_factor)
    # the light and the gyro disagree (wrong gyro frame or scale, a clock off): the fusion is not applied
    # when the median correction exceeds this many of the light's sigmas (shared recordings: 0.1-2.1;
    # index-yank with its gyro read at the wrong range: 6.6) ...
    max_consistency: float = 4.0
    # ... or the gyro links still miss by this many of their sigmas at the median after it (shared
    # recordings 0.16-0.18, KN1 with a 10 % gyro scale error 0.30, index-yank at the wrong range 3.0,
    # a gyro with its axes swapped 71)
    max_gyro_consistency: float = 1.5
    # a long recording is fused in windows of this many seconds (memory: the chain's sparse system is ~6 KB a
    # cycle while it is built), each solved with `margin_s` of its neighbours' cycles on both sides and its own
    # gyro bias; a recording up to window_s + margin_s long is one window (every shared one)
    window_s: float = 120.0
    margin_s: float = 15.0


@dataclass
class Smoothed:
    T_world_obj: np.ndarray          # (n,4,4) all cycles (invalid ones unchanged)
    used: np.ndarray                 # (n,) bool: cycles whose pose was smoothed
    bias: np.ndarray                 # (3,) rad/s residual gyro bias estimated (added to the config's)
    moved_deg: np.ndarray            # (n,) rotation applied to each cycle, degrees (0 where not used)
    gyro_factor: float = 1.0         # the gyro's range correction found (see gyro_range_factor)
    T_light: np.ndarray | None = None   # (n,4,4) the light-only poses it started from (the input's array, not a copy)
    consistency: float = float("nan")   # median correction / the light's sigma (Mahalanobis) of the used cycles
    gyro_consistency: float = float("nan")  # median residual of the gyro links after the fusion / their sigma
    refused: str = ""                   # why the fusion was not applied ("" = applied or nothing to fuse)
    # the windows' biases on a long recording (`bias` is their time-weighted mean): core edges (w+1,) s, biases (w,3)
    bias_edges: np.ndarray | None = None
    biases: np.ndarray | None = None

    def corrected_gyro(self, t_imu: np.ndarray, omega: np.ndarray) -> np.ndarray:
        """`omega` (n,3) rad/s at `t_imu` (n,) with the range factor and the residual bias found (each
        window's own on a long recording): the gyro the fused poses agree with."""
        if self.biases is None or len(self.biases) < 2:
            return omega * self.gyro_factor - self.bias
        w = np.clip(np.searchsorted(self.bias_edges, t_imu, side="right") - 1, 0, len(self.biases) - 1)
        return omega * self.gyro_factor - self.biases[w]


def _qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of quaternions (..., 4) as (x, y, z, w)."""
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack([aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz], -1)


def _rmul(a: Rotation, b: Rotation) -> Rotation:
    """a * b: scipy 1.17's Rotation product costs ~20x a Hamilton product of the quaternions (1.8 ms per 1000)."""
    return Rotation.from_quat(_qmul(a.as_quat(), b.as_quat()))


def _rotvec(r: Rotation) -> np.ndarray:
    """r.as_rotvec() (k,3) (shortest rotation), without scipy 1.17's cost (0.7 ms per 1000)."""
    q = r.as_quat()
    q = np.where(q[:, 3:4] < 0, -q, q)
    n = np.linalg.norm(q[:, :3], axis=1)
    angle = 2 * np.arctan2(n, q[:, 3])
    # small angles: angle / n -> 2 / w (the error is of order n^2, below double precision under 1e-8)
    scale = np.where(n > 1e-8, angle / np.where(n > 1e-8, n, 1.0), 2.0 / q[:, 3])
    return q[:, :3] * scale[:, None]


def gyro_orientation(t_imu: np.ndarray, omega: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The body's integrated rotation Q(t) (quaternions (n,4), xyzw, Q(t_0) = 1) at the sorted
    sample times `t_imu` (n,), from the body-frame rates `omega` (n,3) rad/s (sample i's rate over
    the interval before it). A log-depth prefix product, not a per-sample loop."""
    t = np.asarray(t_imu, float)
    w = np.asarray(omega, float)
    q = Rotation.from_rotvec(np.vstack([np.zeros(3), w[1:] * np.diff(t)[:, None]])).as_quat()
    d = 1
    while d < len(q):
        q = np.concatenate([q[:d], _qmul(q[:-d], q[d:])])
        d *= 2
    return t, q


def gyro_between(t_imu: np.ndarray, omega: np.ndarray, t_q: np.ndarray) -> Rotation:
    """Body-frame rotations from each query time to the next (len(t_q) - 1), from the gyro."""
    t, q = gyro_orientation(t_imu, omega)
    j = np.clip(np.searchsorted(t, t_q, side="right") - 1, 0, len(t) - 1)
    # from sample j on to t_q at the rate of the sample after it
    w = np.asarray(omega, float)[np.minimum(j + 1, len(t) - 1)]
    Q = _rmul(Rotation.from_quat(q[j]), Rotation.from_rotvec(w * np.clip(t_q - t[j], 0, None)[:, None]))
    return _rmul(Q[:-1].inv(), Q[1:])


def gyro_range_factor(R_light: Rotation, dR: Rotation, link: np.ndarray, min_deg: float = 3.0,
                      min_links: int = 10) -> float:
    """The power of two (1/8 .. 2) that turns the gyro's rotation between linked cycles into the light's.

    A gyro scaled for a 2000 deg/s range that is set to 250/500/1000 deg/s reads 8/4/2 times too fast
    (index-yank's Index HMD read at 2000: a factor of 0.247 between light and gyro, i.e. 500 deg/s). The
    range modes are powers of two apart, so the median ratio of the rotation angles over links that
    turn by more than `min_deg` is rounded to one. 1 where the object hardly turns.
    """
    i = np.flatnonzero(link)
    g = np.linalg.norm(_rotvec(dR[i]), axis=1)
    o = np.linalg.norm(_rotvec(_rmul(R_light[i].inv(), R_light[i + 1])), axis=1)
    big = g > np.radians(min_deg)
    if big.sum() < min_links:
        return 1.0
    return float(2.0 ** np.clip(np.round(np.log2(np.median(o[big] / g[big]))), -3, 1))


def _light_covariances(sol: PoseSolution, v: np.ndarray, cfg: SmoothConfig):
    """Per valid cycle: (orientation information (k,3,3), the conditional gain Sigma_tr Sigma_rr^-1 (k,3,3))."""
    m = np.maximum(sol.measurements[v], 7).astype(float)
    s2 = np.maximum(np.nan_to_num(sol.rms_rad[v]) ** 2 * m / (m - 6), cfg.min_sigma_rad ** 2)
    cov = np.linalg.inv(sol.jtj[v] + 1e-12 * np.eye(6)) * s2[:, None, None]
    S_rr, S_tr = cov[:, :3, :3], cov[:, 3:, :3]
    W = np.linalg.inv(S_rr)
    return W, S_tr @ W


def _chain_system(W: np.ndarray, wq: np.ndarray, dt: np.ndarray, link: np.ndarray,
                  R: Rotation, R_light: Rotation, dR: Rotation, b: np.ndarray, huber: float):
    """Normal equations (A sparse (3k+3)^2, g (3k+3,)) of one Gauss-Newton step at the orientations R."""
    import scipy.sparse as sp
    k = len(R_light)
    n = 3 * k + 3
    rows, cols, vals = [], [], []
    g = np.zeros(n)

    def block(i0, j0, M):              # M (p,3,3) at block rows i0 (p,), cols j0 (p,) (index of 3-blocks)
        ii = (3 * i0)[:, None, None] + np.arange(3)[None, :, None]
        jj = (3 * j0)[:, None, None] + np.arange(3)[None, None, :]
        rows.append(np.broadcast_to(ii, M.shape).ravel())
        cols.append(np.broadcast_to(jj, M.shape).ravel())
        vals.append(M.ravel())

    # light terms r = log(R R_light^T), d r / d eps = I (left increments)
    r = _rotvec(_rmul(R, R_light.inv()))
    d2 = np.einsum("ki,kij,kj->k", r, W, r)
    hw = np.minimum(1.0, huber / np.sqrt(np.maximum(d2, 1e-30)))
    Wh = W * hw[:, None, None]
    idx = np.arange(k)
    block(idx, idx, Wh)
    g[:3 * k] += np.einsum("kij,kj->ki", Wh, r).ravel()
    # gyro terms e = log(R_i+1 exp(b dt) dR^T R_i^T); de/d eps_i+1 = I, de/d eps_i = -E, de/db = R_i+1 dt
    i = np.flatnonzero(link)
    Ri, Rn = R[i], R[i + 1]
    E = _rmul(_rmul(_rmul(Rn, Rotation.from_rotvec(b[None] * dt[i, None])), dR[i].inv()), Ri.inv())
    e = _rotvec(E)
    Ji, Jn, Jb = -E.as_matrix(), np.broadcast_to(np.eye(3), (len(i), 3, 3)), Rn.as_matrix() * dt[i, None, None]
    # (a link the light contradicts counts less too: a gyro glitch, a time-base step)
    de = np.sqrt(np.einsum("ki,ki->k", e, e) * wq[i])
    q = (wq[i] * np.minimum(1.0, huber / np.maximum(de, 1e-30)))[:, None, None]
    for (a, Ja) in ((i, Ji), (i + 1, Jn)):
        for (c, Jc) in ((i, Ji), (i + 1, Jn)):
            block(a, c, q * Ja.transpose(0, 2, 1) @ Jc)
        JbTJa = q * Jb.transpose(0, 2, 1) @ Ja
        block(np.full(len(i), k), a, JbTJa)
        block(a, np.full(len(i), k), JbTJa.transpose(0, 2, 1))
        np.add.at(g, (3 * a[:, None] + np.arange(3)), np.einsum("kji,kj->ki", Ja, e) * q[:, :, 0])
    block(np.array([k]), np.array([k]), (q * Jb.transpose(0, 2, 1) @ Jb).sum(0)[None] + 1e-6 * np.eye(3)[None])
    g[3 * k:] += (np.einsum("kji,kj->ki", Jb, e) * q[:, :, 0]).sum(0)
    A = sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))
    return A, g


def _links(tv: np.ndarray, t_imu: np.ndarray, saturated: np.ndarray | None, cfg: SmoothConfig) -> np.ndarray:
    """(k-1,) bool: consecutive valid cycles at times `tv` (k,) the gyro can link: close enough in time,
    no stretch of missing IMU samples and no saturated sample between them."""
    dt = np.diff(tv)
    link = (dt > 0) & (dt <= cfg.max_gap_s)
    bad_t = t_imu[1:][np.diff(t_imu) > 0.05]             # IMU samples after a hole in the stream
    if saturated is not None:
        bad_t = np.r_[bad_t, t_imu[np.asarray(saturated, bool)]]
    if len(bad_t):
        # a bad sample's rate covers the interval before it: it breaks each link that interval touches
        n_before = np.searchsorted(np.sort(bad_t), tv, side="right")
        link &= n_before[1:] == n_before[:-1]
        # (and the sample after the link's end, whose rate carries the last part of the interval)
        j = np.searchsorted(t_imu, tv[1:], side="right")
        nxt = t_imu[np.minimum(j, len(t_imu) - 1)]
        link &= ~np.isin(nxt, bad_t)
    return link


def _gyro_links(t_imu: np.ndarray, omega: np.ndarray, tv: np.ndarray, factor: float = 1.0,
                block: int = 4096) -> Rotation:
    """gyro_between(t_imu, omega * factor, tv) formed `block` cycles at a time over the IMU samples each block
    reaches (the same rotations to rounding; memory of a block, not of the whole stream)."""
    if len(tv) <= block + 1:
        return gyro_between(t_imu, omega * factor, tv)
    out = []
    for j0 in range(0, len(tv) - 1, block):
        j1 = min(j0 + block, len(tv) - 1)
        # from the last sample at or before the block's first cycle to the one after its last (whose rate
        # carries the interval's end)
        s0 = max(int(np.searchsorted(t_imu, tv[j0], side="right")) - 1, 0)
        s1 = int(np.searchsorted(t_imu, tv[j1], side="right")) + 1
        out.append(gyro_between(t_imu[s0:s1], omega[s0:s1] * factor, tv[j0:j1 + 1]))
    return Rotation.concatenate(out)


def _windows(tv: np.ndarray, cfg: SmoothConfig) -> list[tuple[int, int, int, int]]:
    """[(i0, i1, c0, c1)]: the cycles [i0, i1) each window solves and the core [c0, c1) it keeps, of the
    valid cycles at times `tv` (k,); equal cores of at most cfg.window_s."""
    k = len(tv)
    span = float(tv[-1] - tv[0])
    if span <= cfg.window_s + cfg.margin_s:
        return [(0, k, 0, k)]
    edges = np.linspace(tv[0], tv[-1], int(np.ceil(span / cfg.window_s)) + 1)
    cuts = np.r_[0, np.searchsorted(tv, edges[1:-1]), k]
    lo = np.searchsorted(tv, edges[:-1] - cfg.margin_s)
    hi = np.searchsorted(tv, edges[1:] + cfg.margin_s)
    return [(int(a), int(max(b, d)), int(c), int(d)) for a, b, c, d in zip(lo, hi, cuts[:-1], cuts[1:]) if d > c]


def _solve_chain(W, wq, dt, link, R_light: Rotation, dR: Rotation, cfg: SmoothConfig):
    """Gauss-Newton on the chain (module docstring) of one window: orientations R (k,), gyro bias b (3,)."""
    import scipy.sparse.linalg as spl
    R, b = R_light, np.zeros(3)
    for _ in range(cfg.iterations):
        A, g = _chain_system(W, wq, dt, link, R, R_light, dR, b, cfg.huber)
        step = -spl.spsolve(A, g)
        R = _rmul(Rotation.from_rotvec(step[:-3].reshape(-1, 3)), R)
        b = b + step[-3:]
        if np.abs(step[:-3]).max() < 1e-6:          # a microradian
            break
    return R, b


def _fuse_windows(sol: PoseSolution, v: np.ndarray, wq, dt, link, R_light: Rotation, dR: Rotation,
                  cfg: SmoothConfig):
    """The chain solved window by window (`_windows`). Returns the fused orientations (k,) of the valid cycles
    `v` (k,), their position shifts (k,3) and corrections (k,3) (world-frame rotation vectors), the corrections'
    Mahalanobis distances (k,), the gyro links' whitened residuals (k-1,) (NaN where not linked), and the
    windows' (core edges (w+1,) s, biases (w,3), cycles per core (w,))."""
    k = len(v)
    quat, shift, delta, d = R_light.as_quat(), np.zeros((k, 3)), np.zeros((k, 3)), np.zeros(k)
    e_link = np.full(k - 1, np.nan)
    wins = _windows(sol.t[v], cfg)
    biases = np.zeros((len(wins), 3))
    for w, (i0, i1, c0, c1) in enumerate(wins):
        if i1 - i0 < 3:                     # (cycles alone in a window between gaps: kept as the light has them)
            continue
        W, gain = _light_covariances(sol, v[i0:i1], cfg)
        Rl = R_light[i0:i1]
        R, b = _solve_chain(W, wq[i0:i1 - 1], dt[i0:i1 - 1], link[i0:i1 - 1], Rl, dR[i0:i1 - 1], cfg)
        core = slice(c0 - i0, c1 - i0)
        dl = _rotvec(_rmul(R[core], Rl[core].inv()))            # world-frame left increments
        quat[c0:c1], delta[c0:c1], biases[w] = R[core].as_quat(), dl, b
        shift[c0:c1] = np.einsum("kij,kj->ki", gain[core], dl)
        d[c0:c1] = np.sqrt(np.einsum("ki,kij,kj->k", dl, W[core], dl))
        # the gyro links that start in the core
        i = c0 + np.flatnonzero(link[c0:min(c1, k - 1)])
        li = i - i0
        e = _rotvec(_rmul(_rmul(_rmul(R[li + 1], Rotation.from_rotvec(b[None] * dt[i, None])), dR[i].inv()),
                          R[li].inv()))
        e_link[i] = np.sqrt(np.einsum("ki,ki->k", e, e) * wq[i])
    t = sol.t[v]
    edges = np.r_[-np.inf, [t[c0] for _, _, c0, _ in wins[1:]], np.inf]
    return Rotation.from_quat(quat), shift, delta, d, e_link, (edges, biases, [c1 - c0 for _, _, c0, c1 in wins])


def sorted_imu(t_imu, *columns):
    """(t (n,) float, *columns) of an IMU stream in time order; a column None stays None, the others as
    given (float or bool arrays sample for sample). No copy when the stream already is in order (a long
    recording's stream is most of its memory)."""
    t_imu = np.asarray(t_imu, float)
    if len(t_imu) < 2 or np.all(t_imu[1:] >= t_imu[:-1]):
        return (t_imu, *columns)
    order = np.argsort(t_imu, kind="stable")
    return (t_imu[order], *(None if c is None else np.asarray(c)[order] for c in columns))


def smooth_poses(sol: PoseSolution, t_imu: np.ndarray, omega: np.ndarray, cfg: SmoothConfig | None = None,
                 saturated: np.ndarray | None = None) -> Smoothed:
    """Light poses of `sol` with their orientations fused with the gyro (see the module docstring).

    `t_imu` (n,) s on the light's clock, `omega` (n,3) rad/s in the pose frame (imu.gyro_in_pose_frame),
    `saturated` (n,) bool: samples at the gyro's full scale (the rotation between the cycles around
    them is unknown, so the chain is cut there).
    Cycles outside the IMU's span or without a fit's J^T J are left as they are. A recording longer than
    cfg.window_s is fused in overlapping windows (`_windows`; memory bounded, each window its own bias).
    """
    cfg = cfg or SmoothConfig()
    T = sol.T_world_obj.copy()
    n_all = len(sol.t)
    used = np.zeros(n_all, bool)
    moved = np.zeros(n_all)
    t_imu, omega, saturated = sorted_imu(t_imu, np.asarray(omega, float),
                                         None if saturated is None else np.asarray(saturated, bool))
    if sol.jtj is None or len(t_imu) < 2:
        return Smoothed(T, used, np.zeros(3), moved, 1.0, sol.T_world_obj)
    ok = sol.valid & (np.abs(sol.jtj).sum(axis=(1, 2)) > 0) & (sol.t >= t_imu[0]) & (sol.t <= t_imu[-1])
    v = np.flatnonzero(ok)
    if len(v) < 3:
        return Smoothed(T, used, np.zeros(3), moved, 1.0, sol.T_world_obj)
    tv = sol.t[v]
    dt = np.diff(tv)
    link = _links(tv, t_imu, saturated, cfg)
    dR = _gyro_links(t_imu, omega, tv)
    R_light = Rotation.from_matrix(sol.T_world_obj[v, :3, :3])
    factor = gyro_range_factor(R_light, dR, link) if cfg.fit_range else 1.0
    if factor != 1.0:
        dR = _gyro_links(t_imu, omega, tv, factor)
    theta = np.linalg.norm(dR.as_rotvec(), axis=1)
    wq = 1.0 / (cfg.gyro_arw ** 2 * np.maximum(dt, 1e-4) + (cfg.gyro_scale * theta) ** 2)
    R, shift, delta, d, e_link, (edges, biases, n_core) = _fuse_windows(sol, v, wq, dt, link, R_light, dR, cfg)
    cons = float(np.median(d))
    e_ok = e_link[link]
    gcons = float(np.median(e_ok)) if len(e_ok) else 0.0
    b = np.average(biases, axis=0, weights=n_core) if len(biases) > 1 else biases[0]
    if not (cons <= cfg.max_consistency and gcons <= cfg.max_gyro_consistency):
        return Smoothed(T, used, b, moved, factor, sol.T_world_obj, cons, gcons,
                        f"the gyro contradicts the light (median correction {cons:.1f} sigma of the light's "
                        f"orientation, limit {cfg.max_consistency:g}; median gyro link residual {gcons:.2f} of its "
                        f"sigma, limit {cfg.max_gyro_consistency:g}): light-only poses kept", edges, biases)
    T[v, :3, :3] = R.as_matrix()
    T[v, :3, 3] += shift
    used[v] = True
    moved[v] = np.degrees(np.linalg.norm(delta, axis=1))
    return Smoothed(T, used, b, moved, factor, sol.T_world_obj, cons, gcons, "", edges, biases)
