"""Accelerometer-fused positions of a recording solved after the fact (a linear smoother).

The light pins each cycle's position to its fit's covariance, and nothing ties one cycle to the
next: a cycle with few sensors or a bad sweep moves the pose by millimetres that the motion does
not support. The accelerometer measures the motion between the cycles. With the orientations
known (the gyro-fused ones of `smooth.smooth_poses`, carried between the cycles by the gyro), the
specific force rotated into the world is linear in everything else, so positions, velocities, a
constant accelerometer bias b and per-axis scale error s (IMU frame) and the world's gravity g are
one sparse linear least-squares problem (the batch form of an error-state Kalman smoother over the
cycles):

    sum_i |p_i - p_i_light|^2_{Sigma_i^-1}
    + sum_i |(p_i+1 - p_i - v_i dt - g dt^2/2 - dP_i + MP_i b - SP_i s,
              v_i+1 - v_i - g dt - dV_i + MV_i b - SV_i s)|^2_{Q_i^-1}
    + |b|^2 / sigma_b^2 + |s|^2 / sigma_s^2

p_i is the IMU's own point (the accelerometer measures its acceleration, so no lever-arm terms),
p_i_light the light's, Sigma_i the fit's position covariance given its orientation; dV_i, dP_i
the single and double integrals of R_world_imu(t) f(t) over the link (f the measured specific
force), MV_i, MP_i those of R_world_imu(t) (what the bias does to them), SV_i, SP_i those of
R_world_imu(t) diag(f(t)) (what the scale error does); Q_i the white
acceleration noise q over dt (dt^3/3, dt^2/2, dt). Huber weights on both kinds of term (a cycle
the motion contradicts, an IMU glitch) by iterated reweighting. A link is cut where the IMU stream
has a hole or the accelerometer or gyro is at full scale (the true value is unknown: index-yank's
Index HMD clips at 4 g for 70 ms), and across a gap between cycles over 0.1 s. The fusion is refused, light positions kept, where the light and
the accelerometer disagree: the gravity found far from 9.81 m/s^2 (a wrong scale or frame), or the
corrections far above the light's sigmas.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .solver import PoseSolution

G0 = 9.80665
NG = 9        # global unknowns: accelerometer bias (3, m/s^2), scale error per axis (3), world gravity (3, m/s^2)


@dataclass
class AccelConfig:
    # m/s^2/sqrt(Hz): white acceleration noise of the links (sensor, orientation error x g, timing, vibration).
    # Chosen on held-out light (bench_lighthouse_heldout.py), never on a reference: from 1.0 down to 0.03 the
    # left-out cycles' excess residual falls on every shared device but the two haagh controllers, whose
    # optimum is 0.1-0.2; 0.1 is better than the Hermite curve on all seven.
    acc_noise: float = 0.1
    acc_scale_err: float = 0.01     # relative error of the measured acceleration (scale, misalignment)
    bias_sigma: float = 0.5         # m/s^2: prior on the accelerometer bias left after the config's
    scale_sigma: float = 0.02       # prior on its relative scale error per axis left after the config's
    max_gap_s: float = 0.1          # no link across a gap between cycles longer than this
    huber: float = 3.0
    iterations: int = 4
    window_s: float = 60.0          # solved in windows this long (memory; a bias that drifts)
    max_consistency: float = 4.0    # refused when the median light correction exceeds this many of its sigmas
    max_gravity_err: float = 0.05   # ... or |g| found is this far (relative) from 9.81


@dataclass
class AccelFused:
    T_world_obj: np.ndarray         # (n,4,4) all cycles; positions fused where `used`
    used: np.ndarray                # (n,) bool
    bias: np.ndarray                # (3,) m/s^2 accelerometer bias found (IMU frame)
    gravity: np.ndarray             # (3,) m/s^2 world gravity found (points down)
    consistency: float = float("nan")   # median light correction / its sigma (Mahalanobis)
    link_consistency: float = float("nan")  # median whitened link residual per component
    refused: str = ""
    extra_T: np.ndarray | None = None   # (m,4,4) poses at the `extra_t` query times (no light of their own)
    scale: np.ndarray | None = None     # (3,) relative accelerometer scale error found per axis
    nodes: tuple | None = None          # (t (k,), IMU-point p (k,3), v (k,3), linked node pairs (L,), bias, scale
                                        # and gravity (k,9)) of the smoother, for accel_rate_poses


def _cumulative(t: np.ndarray, F: np.ndarray):
    """Single and double integrals V, P (n, c) at the sample times of the piecewise-constant F (n, c)
    (sample j's value over the interval before it), and a function giving both at any times."""
    dt = np.r_[0.0, np.diff(t)][:, None]
    V = np.cumsum(F * dt, axis=0)
    Vprev = V - F * dt
    P = np.cumsum(Vprev * dt + 0.5 * F * dt * dt, axis=0)

    def at(tq):
        j = np.clip(np.searchsorted(t, tq, side="left"), 1, len(t) - 1)      # sample whose interval holds tq
        s = (tq - t[j - 1])[:, None]
        V0 = V[j - 1]
        return V0 + F[j] * s, P[j - 1] + V0 * s + 0.5 * F[j] * s * s
    return at


def _link_ok(tn: np.ndarray, t_imu: np.ndarray, bad: np.ndarray, max_gap_s: float) -> np.ndarray:
    """(k-1,) bool: node pairs the IMU links (close in time, inside the stream, no bad sample on the way)."""
    dt = np.diff(tn)
    ok = (dt > 0) & (dt <= max_gap_s) & (tn[:-1] >= t_imu[0]) & (tn[1:] <= t_imu[-1])
    bad_t = np.r_[t_imu[1:][np.diff(t_imu) > 0.05], t_imu[bad]]
    if len(bad_t):
        # a sample covers the interval before it: the first sample after a node's time belongs to its link
        n = np.searchsorted(np.sort(bad_t), tn, side="left")
        ok &= n[1:] == n[:-1]
        j = np.searchsorted(t_imu, tn[1:], side="left")
        ok &= ~np.isin(t_imu[np.minimum(j, len(t_imu) - 1)], bad_t)
    return ok


def _link_terms(tn, link, at_V, cfg: AccelConfig):
    """Whitened rows of the links: (rows (L,6,21) over [p_i v_i p_i+1 v_i+1 b s g], constants (L,6)), and the
    link indices L."""
    i = np.flatnonzero(link)
    dt = (tn[i + 1] - tn[i])
    V0, P0 = at_V(tn[i])
    V1, P1 = at_V(tn[i + 1])
    dV = V1 - V0
    dP = P1 - P0 - V0 * dt[:, None]
    f_dV, MV, SV = dV[:, :3], dV[:, 3:12].reshape(-1, 3, 3), dV[:, 12:].reshape(-1, 3, 3)
    f_dP, MP, SP = dP[:, :3], dP[:, 3:12].reshape(-1, 3, 3), dP[:, 12:].reshape(-1, 3, 3)
    I = np.eye(3)
    L = len(i)
    J = np.zeros((L, 6, 6 + 6 + NG))
    J[:, :3, 0:3], J[:, :3, 3:6], J[:, :3, 6:9] = -I, -dt[:, None, None] * I, I
    J[:, :3, 12:15], J[:, :3, 15:18], J[:, :3, 18:21] = MP, -SP, -0.5 * (dt ** 2)[:, None, None] * I
    J[:, 3:, 3:6], J[:, 3:, 9:12] = -I, I
    J[:, 3:, 12:15], J[:, 3:, 15:18], J[:, 3:, 18:21] = MV, -SV, -dt[:, None, None] * I
    c = np.concatenate([-f_dP, -f_dV], axis=1)                # residual = J x + c
    # white acceleration noise q (plus a share of the measured change of velocity for the scale error)
    q = cfg.acc_noise ** 2 + (cfg.acc_scale_err * np.linalg.norm(f_dV, axis=1) / dt) ** 2 * dt
    C = np.stack([np.stack([dt ** 3 / 3, dt ** 2 / 2], -1), np.stack([dt ** 2 / 2, dt], -1)], -2) * q[:, None, None]
    Wh = np.linalg.inv(np.linalg.cholesky(C))                  # (L,2,2): whitening of (position, velocity)
    W6 = np.kron(Wh, I)                                        # (L,6,6)
    return W6 @ J, np.einsum("lij,lj->li", W6, c), i


def _position_information(sol: PoseSolution, v: np.ndarray, min_sigma_rad: float = 3e-4) -> np.ndarray:
    """(k,3,3) information of the light's position of the cycles `v` given their orientation:
    the inverse of Sigma_tt - Sigma_tr Sigma_rr^-1 Sigma_rt = (J^T J)_tt / sigma^2 (rms-based sigma)."""
    m = np.maximum(sol.measurements[v], 7).astype(float)
    s2 = np.maximum(np.nan_to_num(sol.rms_rad[v]) ** 2 * m / (m - 6), min_sigma_rad ** 2)
    return sol.jtj[v][:, 3:, 3:] / s2[:, None, None]


def _normal_equations(k, h, Wzh, zh, wl, li, JtJ, Jtc, wk, cfg: AccelConfig):
    """The weighted normal equations, split for a banded solve: (node part in upper banded storage (12, 6k),
    node-global coupling (6k, NG), global part (NG, NG), right-hand sides (6k,), (NG,))."""
    n, u = 6 * k, 11
    ab = np.zeros((u + 1, n))
    B = np.zeros((n, NG))
    g = np.zeros(n)
    Hl = Wzh * wl[:, None, None]                                   # light: w W on the position block
    for a in range(3):
        for b in range(a, 3):
            ab[u + a - b, 6 * h + b] += Hl[:, a, b]
    g[(6 * h[:, None] + np.arange(3)).ravel()] += np.einsum("kij,kj->ki", Hl, zh).ravel()
    H = JtJ * wk[:, None, None]                                    # (L,21,21)
    gl = -Jtc * wk[:, None]
    for par in (0, 1):          # links of one parity share no node: plain (unbuffered) adds are safe
        m = li % 2 == par
        s0, Hm = 6 * li[m], H[m]
        for a in range(12):
            ab[u + a - np.arange(a, 12)[:, None], s0[None] + np.arange(a, 12)[:, None]] += Hm[:, a, a:12].T
        idx = s0[:, None] + np.arange(12)
        B[idx] += Hm[:, :12, 12:]
        g[idx] += gl[m, :12]
    C = H[:, 12:, 12:].sum(0) + np.diag(np.r_[np.full(3, cfg.bias_sigma ** -2), np.full(3, cfg.scale_sigma ** -2),
                                              np.zeros(3)])
    # weak priors (1/(1000 km)^2 on positions, 1/(100 m/s)^2 on velocities): only what no light or link holds
    ab[u] += np.tile(np.r_[np.full(3, 1e-12), np.full(3, 1e-4)], k)
    return ab, B, C, g, gl[:, 12:].sum(0)


def _solve(tn, z, Wz, has_light, link_rows, cfg: AccelConfig):
    """Positions, velocities (k,3) each, bias, scale error, gravity (3,) of the nodes at times `tn` (k,) from the
    light positions `z` (k,3) with information `Wz` (k,3,3) where `has_light`, and the links' whitened rows;
    with the residuals (light Mahalanobis (h,), link rms per component (L,)) of the last reweighting.
    A banded Cholesky solve of the node part and a Schur complement for the globals."""
    from scipy.linalg import cho_solve, cho_factor, solveh_banded
    k = len(tn)
    Jl, cl, li = link_rows
    h = np.flatnonzero(has_light)
    Lz = np.linalg.cholesky(Wz[h] + 1e-9 * np.eye(3))
    wl, wk = np.ones(len(h)), np.ones(len(li))
    cols_link = 6 * li[:, None] + np.arange(12)[None]
    JlT = np.transpose(Jl, (0, 2, 1))
    JtJ, Jtc = JlT @ Jl, (JlT @ cl[:, :, None])[:, :, 0]
    for it in range(cfg.iterations):
        ab, B, C, g, gg = _normal_equations(k, h, Wz[h], z[h], wl, li, JtJ, Jtc, wk, cfg)
        Y = solveh_banded(ab, np.column_stack([B, g]), check_finite=False)
        AiB, Aig = Y[:, :NG], Y[:, NG]
        xg = cho_solve(cho_factor(C - B.T @ AiB), gg - B.T @ Aig)
        xn = Aig - AiB @ xg
        p, v = xn.reshape(k, 6)[:, :3], xn.reshape(k, 6)[:, 3:]
        dl = np.linalg.norm(np.einsum("kji,kj->ki", Lz, p[h] - z[h]), axis=1)
        xl = np.concatenate([xn[cols_link], np.broadcast_to(xg, (len(li), NG))], 1)
        dk = np.linalg.norm((Jl @ xl[:, :, None])[:, :, 0] + cl, axis=1) / np.sqrt(6)
        wl_new = np.minimum(1.0, cfg.huber / np.maximum(dl, 1e-12))
        wk_new = np.minimum(1.0, cfg.huber / np.maximum(dk, 1e-12))
        settled = max(np.abs(wl_new - wl).max(initial=0), np.abs(wk_new - wk).max(initial=0)) < 0.02
        wl, wk = wl_new, wk_new
        if settled:                     # the weights no longer move: another solve would give the same
            break
    return p, v, xg[:3], xg[3:6], xg[6:], dl, dk


def _integrand(R_wi: np.ndarray, f_imu: np.ndarray) -> np.ndarray:
    """(m,21) what the links integrate: R_world_imu f (the specific force in the world), R_world_imu (the bias's
    effect), R_world_imu diag(f) (the scale error's), from rotations (m,3,3) and specific forces (m,3)."""
    return np.concatenate([np.einsum("mij,mj->mi", R_wi, f_imu), R_wi.reshape(-1, 9),
                           (R_wi * f_imu[:, None, :]).reshape(-1, 9)], 1)


def _orientations(sol: PoseSolution, t_imu, omega, t_extra, max_gap_s: float):
    """World-from-pose rotations (m,3,3) at the IMU samples and the extra times merged (sorted times (m,)),
    from the light (smoothed) orientations carried by the gyro; and the index of each IMU sample in them."""
    from .imu import imu_rate_poses
    tm = np.r_[t_imu, t_extra]
    o = np.argsort(tm, kind="stable")
    tm = tm[o]
    # an extra time splits a sample's interval: both parts turn at that sample's rate
    j = np.clip(np.searchsorted(t_imu, tm, side="left"), 0, len(t_imu) - 1)
    _, T, _ = imu_rate_poses(sol, tm, omega[j], max_gap_s)
    return tm, T[:, :3, :3], j


def fuse_positions(sol: PoseSolution, t_imu: np.ndarray, omega: np.ndarray, acc_imu: np.ndarray,
                   T_pose_imu: np.ndarray, bad: np.ndarray | None = None, cfg: AccelConfig | None = None,
                   extra_t: np.ndarray | None = None) -> AccelFused:
    """The valid poses of `sol` with positions fused with the accelerometer (see the module docstring).

    `t_imu` (n,) s on the light's clock; `omega` (n,3) rad/s in the pose frame; `acc_imu` (n,3) m/s^2
    specific force in the IMU frame (imu.acc_in_imu_frame); `T_pose_imu` (4,4) the IMU in the pose frame;
    `bad` (n,) bool samples not to integrate (accelerometer or gyro at full scale). The orientations are
    sol's (fuse the gyro first: smooth.smooth_poses). `extra_t` (m,): times without light of their own at
    which poses are predicted too (`AccelFused.extra_T`; NaN where no link reaches).
    Solved in windows of `cfg.window_s` (memory bounded on long recordings; each window its own bias, scale
    and gravity: a bias drifts while the device warms up); the figures reported are the largest window's.
    """
    cfg = cfg or AccelConfig()
    extra_t = np.zeros(0) if extra_t is None else np.asarray(extra_t, float)
    from .smooth import sorted_imu
    t_imu, omega, acc, bad = sorted_imu(t_imu, np.asarray(omega, float), np.asarray(acc_imu, float),
                                        None if bad is None else np.asarray(bad, bool))
    bad = np.zeros(len(t_imu), bool) if bad is None else bad
    if len(t_imu) < 2 or sol.jtj is None:
        return _fuse_window(sol, t_imu, omega, acc, T_pose_imu, bad, cfg, extra_t)
    edges = np.arange(t_imu[0], t_imu[-1] + cfg.window_s, cfg.window_s)
    if len(edges) <= 2:
        return _fuse_window(sol, t_imu, omega, acc, T_pose_imu, bad, cfg, extra_t)
    parts = []
    for a, b in zip(edges[:-1], edges[1:]):
        cyc, ex = (sol.t >= a) & (sol.t < b), (extra_t >= a) & (extra_t < b)
        # (the samples a link's end reaches into: up to the first after the window)
        m = (t_imu >= a) & (t_imu < b + cfg.max_gap_s)
        if cyc.sum() >= 3 and m.sum() >= 2:
            parts.append((cyc, ex, _fuse_window(sol.select(cyc), t_imu[m], omega[m], acc[m], T_pose_imu, bad[m], cfg,
                                                extra_t[ex])))
    return _merge_windows(sol, extra_t, parts)


def _merge_windows(sol: PoseSolution, extra_t: np.ndarray, parts) -> AccelFused:
    """One AccelFused from the windows' [(cycles (n,) bool, extra times (m,) bool, AccelFused)]."""
    T, used = sol.T_world_obj.copy(), np.zeros(len(sol.t), bool)
    extra_T = np.full((len(extra_t), 4, 4), np.nan)
    nodes, refused, k0 = [], [], 0
    for cyc, ex, r in parts:
        T[cyc], used[cyc], extra_T[ex] = r.T_world_obj, r.used, r.extra_T
        if r.refused:
            refused.append(f"{sol.t[cyc][0]:.1f}-{sol.t[cyc][-1]:.1f} s: {r.refused}")
        if r.nodes is not None:
            tn, p, v, li, X = r.nodes
            nodes.append((tn, p, v, li + k0, X))
            k0 += len(tn)
    if not parts:
        return AccelFused(T, used, np.zeros(3), np.zeros(3), extra_T=extra_T)
    big = max(parts, key=lambda q: q[2].used.sum())[2]
    cat = tuple(np.concatenate([n[i] for n in nodes]) for i in range(5)) if nodes else None
    return AccelFused(T, used, big.bias, big.gravity, big.consistency, big.link_consistency, "; ".join(refused),
                      extra_T, big.scale, cat)


def _fuse_window(sol: PoseSolution, t_imu, omega, acc, T_pose_imu, bad, cfg: AccelConfig, extra_t) -> AccelFused:
    """fuse_positions over one window, on IMU samples sorted in time."""
    T = sol.T_world_obj.copy()
    n_all = len(sol.t)
    none = AccelFused(T, np.zeros(n_all, bool), np.zeros(3), np.zeros(3), extra_T=np.full((len(extra_t), 4, 4), np.nan))
    v = np.flatnonzero(sol.valid & (sol.t >= t_imu[0]) & (sol.t <= t_imu[-1])) \
        if sol.jtj is not None and len(t_imu) > 1 else np.zeros(0, int)
    if len(v) < 3:
        return none
    tm, R_wp, j = _orientations(sol, t_imu, omega, extra_t, cfg.max_gap_s)
    r_p = T_pose_imu[:3, 3]
    at_V = _cumulative(tm, _integrand(R_wp @ T_pose_imu[:3, :3], acc[j]))
    tn = np.r_[sol.t[v], extra_t]
    on = np.argsort(tn, kind="stable")
    tn = tn[on]
    has_light = on < len(v)
    R_node = np.empty((len(tn), 3, 3))
    R_node[has_light] = sol.T_world_obj[v[on[has_light]], :3, :3]
    R_node[~has_light] = R_wp[np.searchsorted(tm, tn[~has_light])]
    z = np.zeros((len(tn), 3))
    z[has_light] = sol.T_world_obj[v[on[has_light]], :3, 3] + R_node[has_light] @ r_p
    Wz = np.zeros((len(tn), 3, 3))
    Wz[has_light] = _position_information(sol, v[on[has_light]])
    link = _link_ok(tn, t_imu, bad, cfg.max_gap_s)
    rows = _link_terms(tn, link, at_V, cfg)
    if len(rows[2]) < 3:
        return none
    p, vel, b, scale, g, dl, dk = _solve(tn, z, Wz, has_light, rows, cfg)
    cons, kcons = float(np.median(dl)), float(np.median(dk))
    gerr = abs(np.linalg.norm(g) / G0 - 1)
    # a node no link reaches keeps its light position (or has none)
    linked = np.zeros(len(tn), bool)
    linked[rows[2]] = linked[rows[2] + 1] = True
    p_pose = p - R_node @ r_p
    extra_T = np.full((len(extra_t), 4, 4), np.nan)
    ex = ~has_light & linked
    E = np.tile(np.eye(4), (ex.sum(), 1, 1))
    E[:, :3, :3], E[:, :3, 3] = R_node[ex], p_pose[ex]
    extra_T[on[ex] - len(v)] = E
    if not (cons <= cfg.max_consistency and gerr <= cfg.max_gravity_err):
        return AccelFused(T, np.zeros(n_all, bool), b, g, cons, kcons,
                          f"the accelerometer contradicts the light (median correction {cons:.1f} sigma of the light's "
                          f"position, limit {cfg.max_consistency:g}; gravity found {np.linalg.norm(g):.2f} m/s^2): "
                          "light positions kept", none.extra_T, scale)
    use = has_light & linked
    idx = v[on[use]]
    T[idx, :3, 3] = p_pose[use]
    used = np.zeros(n_all, bool)
    used[idx] = True
    X = np.broadcast_to(np.r_[b, scale, g], (len(tn), NG))
    return AccelFused(T, used, b, g, cons, kcons, "", extra_T, scale, (tn, p, vel, rows[2], X))


def accel_rate_poses(sol: PoseSolution, t_imu: np.ndarray, omega: np.ndarray, acc_imu: np.ndarray,
                     T_pose_imu: np.ndarray, fused: AccelFused, max_gap_s: float = 0.1,
                     bad: np.ndarray | None = None, block: int = 3000):
    """Poses at the IMU sample times between the fixes: (t (n,) sorted, T_world_obj (n,4,4), valid (n,)).

    Orientation as `imu.imu_rate_poses` (the gyro between the fixes of `sol`, which `fused` came from); the
    position, between two nodes the accelerometer fusion linked, integrated from the first node's smoothed
    position and velocity through the measured specific force with the bias, scale error and gravity it found,
    the small mismatch at the second node spread linearly over the interval; after the last node of a linked
    run, dead-reckoned the same way up to `max_gap_s` or the first `bad` (n,) sample (clipped). Elsewhere
    imu_rate_poses' own (through the fused positions). The integrals are formed `block` nodes at a time.
    """
    from dataclasses import replace
    from .imu import imu_rate_poses
    t, T, ok = imu_rate_poses(replace(sol, T_world_obj=fused.T_world_obj), t_imu, omega, max_gap_s)
    if fused.nodes is None or len(t) < 2:
        return t, T, ok
    order = np.argsort(np.asarray(t_imu, float), kind="stable")
    acc = np.asarray(acc_imu, float)[order]
    tn, p, v, li, X = fused.nodes
    linked = np.zeros(len(tn), bool)                 # node i -> i+1 linked
    linked[li] = True
    arrived = np.zeros(len(tn), bool)                # node i's velocity known from the link before it
    arrived[li + 1] = True
    i = np.searchsorted(tn, t, side="right") - 1
    ic = np.maximum(i, 0)
    m = ok & (i >= 0) & linked[ic]
    # after the last fix of a run: dead-reckoned from its position and velocity (not held), up to max_gap_s
    # and the first clipped sample
    n_bad = np.cumsum(np.zeros(len(t), bool) if bad is None else np.asarray(bad, bool)[order])
    tail = (ok & (i >= 0) & ~linked[ic] & arrived[ic] & (t - tn[ic] <= max_gap_s)
            & (n_bad == n_bad[np.searchsorted(t, tn[ic], side="left")]))
    R_wp, r_p = T[:, :3, :3], T_pose_imu[:3, 3]
    for k0 in range(0, len(tn), block):
        sel = np.flatnonzero((m | tail) & (ic >= k0) & (ic < k0 + block))
        if not len(sel):
            continue
        # the samples from before the block's first node to after its last sample
        lo = max(int(np.searchsorted(t, tn[k0], side="left")) - 1, 0)
        hi = min(int(sel[-1]) + 2, len(t))
        hi = max(hi, min(int(np.searchsorted(t, tn[min(k0 + block, len(tn) - 1)], side="right")) + 1, len(t)))
        at_V = _cumulative(t[lo:hi], _integrand(R_wp[lo:hi] @ T_pose_imu[:3, :3], acc[lo:hi]))
        T[sel, :3, 3] = _carried(at_V, tn, p, v, X, ic[sel], t[sel], m[sel]) \
            - np.einsum("mij,j->mi", R_wp[sel], r_p)
    return t, T, ok


def _carried(at_V, tn, p, v, X, i, tq, between) -> np.ndarray:
    """IMU-point positions (m,3) at `tq` (m,) carried from nodes `i` (m,) through the integrals `at_V`; where
    `between`, with the mismatch at node i+1 spread linearly over the link."""
    def forward(k, tt):
        d = tt - tn[k]
        V0, P0 = at_V(tn[k])
        V1, P1 = at_V(tt)
        dP = P1 - P0 - V0 * d[:, None]
        x = X[k]
        return (p[k] + v[k] * d[:, None] + 0.5 * x[:, 6:] * d[:, None] ** 2 + dP[:, :3]
                - (dP[:, 3:12].reshape(-1, 3, 3) @ x[:, :3, None])[:, :, 0]
                + (dP[:, 12:].reshape(-1, 3, 3) @ x[:, 3:6, None])[:, :, 0])
    out = forward(i, tq)
    if between.any():
        k = i[between]
        frac = ((tq[between] - tn[k]) / (tn[k + 1] - tn[k]))[:, None]
        out[between] += (p[k + 1] - forward(k, tn[k + 1])) * frac
    return out
