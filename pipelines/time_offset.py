"""The camera-to-tracker time offset, estimated from the data.

Convention: a frame stamped t was taken at tracker time t + offset (the simulator's `--latency-ms L`
stamps frames L after their exposure: offset = -L).

Method, first: the depth. Healthy frame pairs (up to DEPTH_MAX_GAP = 8 frames apart, one segment, none in a
segment an unreturned step began where enough others are (_outside_steps), at most
DEPTH_PAIRS_PER_FRAME a frame) are compared at their tracker poses, the stream read at frame time + each
candidate offset with its rotation averaged over +-DEPTH_SMOOTH_SAMPLES sample intervals (point-to-plane
residuals, truncated, correspondences found every DEPTH_REQUERY offsets; no registration): an offset
error moves each frame by its velocity and turns it by its angular velocity times the error, so pairs
whose motion differs disagree, through translation as well as rotation. The minimum of the summed cost
over +-search_s, refined by a parabola, is the estimate; its sigma is the delete-a-block jackknife; it is
taken when the cost rises clearly away from it, the sigma is within time_offset_depth_max_sigma_s and the
two halves agree within their own sigmas (depth_curve, fit_depth_offset, _halves_tolerance); a depth
estimate up to time_offset_max_sigma_s is the fallback where the rotations cannot tell either.

Where the depth cannot tell, the rotations: consecutive healthy frames (gaps of 1 and 2 frames) are registered to each other (point-to-plane
ICP at the coarse levels, Open3D), which measures the camera's relative rotation without the tracker's
clock. The tracker's relative rotation between the frame times shifted by a candidate offset must match
it. The tracker is read only where its stream is healthy: a pair whose shifted times fall in a fault
the stream analysis found (hold, jump, step, loss, IMU stretch) costs a fixed cap at that offset, as
does a residual beyond the cap (a failed registration, a fault nobody found), so faults near some pairs
cannot pull the minimum to the offsets where those pairs drop out (they did: errors up to 35 ms). The
rotation is averaged over +-8 ms around each time (the jitter of a fast stream is as large as what the
offset changes). The offset is the minimum of that truncated cost over +-search_s, refined as the vertex
of a parabola through the least squares of the clean pairs; its sigma is the larger of the parabola's
and the delete-a-block jackknife over five stretches of the session (what independent stretches show).
It is applied only when the motion reveals it (sigma <= time_offset_max_sigma_s, a minimum inside the
search) and the first and the second half of the pairs agree, even within 3 sigma of 0; otherwise it stays 0
(with a warning). Only changes of the angular velocity reveal an offset (a constant turn gives the same
relative rotations at any shift).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from scanmap import geometry
from scanmap.config import Config
from scanmap.errors import warn

SMOOTH_HALF_S = 0.008      # the tracker's rotation is averaged over +-this around each sampled time
REFINE_HALF_S = 0.012      # the least-squares parabola is fitted over +-this around the robust minimum


@dataclass
class TimeOffset:
    offset_s: float = 0.0              # applied offset
    sigma_s: float | None = None       # its standard uncertainty (None: not estimated)
    estimate_s: float | None = None    # the estimate, applied or not
    pairs: int = 0
    status: str = "not estimated"
    halves_s: list[float] | None = None  # the estimates of the first and the second half of the pairs
    notes: list[str] = field(default_factory=list)
    method: str = ""                     # "depth" (depth_curve) | "rotation" (fit_offset) | "" (not estimated)

    def report_fields(self) -> dict:
        """What report.json carries: time_offset_s, time_offset_sigma_s and the whole estimate."""
        return {"time_offset_s": self.offset_s, "time_offset_sigma_s": self.sigma_s, "time_offset": self.to_dict()}

    def to_dict(self) -> dict:
        return {"time_offset_s": self.offset_s, "time_offset_sigma_s": self.sigma_s, "estimate_s": self.estimate_s,
                "pairs": self.pairs, "status": self.status, "halves_s": self.halves_s, "notes": self.notes,
                "method": self.method}


def _rotation_information(clouds, i: int, j: int, T_ij: np.ndarray, reg_cfg) -> np.ndarray:
    """(3, 3) information of the measured relative rotation R_ci_cj, as a right perturbation
    (R_meas exp(r)), with the translation marginalised out (a rotation the geometry can trade for a
    translation is worth little), per correspondence."""
    from scipy.spatial import cKDTree

    from .registration import _information

    q = clouds[i].points
    H, count, _ = _information(clouds[j].points, T_ij, q, clouds[i].normals, cKDTree(q), T_ij[:3, 3],
                               reg_cfg.distance_factor * reg_cfg.voxels[-1])
    if count < 50:
        return np.zeros((3, 3))
    H = H / count
    Hm = H[:3, :3] - H[:3, 3:] @ np.linalg.pinv(H[3:, 3:]) @ H[3:, :3]
    R = T_ij[:3, :3]
    return R.T @ Hm @ R


def measured_rotations(clouds, T_world_camera: np.ndarray, pairs: list[tuple[int, int]], reg_cfg,
                       information: bool = False, n_levels: int | None = None):
    """Relative camera rotations R_ci_cj (k, 3, 3) of frame pairs registered to each other (ICP from the
    tracker's relative pose at the n_levels coarsest voxels, None = all), which pairs registered (k,)
    bool and (information=True) the rotations' information (k, 3, 3) (_rotation_information)."""
    from .registration import _o3d_cloud, icp

    R = np.tile(np.eye(3), (len(pairs), 1, 1))
    W = np.zeros((len(pairs), 3, 3))
    ok = np.zeros(len(pairs), bool)
    for k, (i, j) in enumerate(pairs):
        tgt = _o3d_cloud(clouds[i].points, clouds[i].normals)
        levels = [tgt.voxel_down_sample(v) if v > reg_cfg.voxels[-1] else tgt for v in reg_cfg.voxels[:n_levels]]
        init = geometry.invert(T_world_camera[i]) @ T_world_camera[j]
        T_ij, fit, _ = icp(_o3d_cloud(clouds[j].points, clouds[j].normals), levels, init, reg_cfg, slice(0, n_levels))
        d, a = geometry.pose_error(init, T_ij)
        # a registration that lost the scene, or moved far from the tracker's guess, measures nothing
        ok[k] = fit >= reg_cfg.min_fitness and d < 0.1 and np.degrees(a) < 5.0
        R[k] = T_ij[:3, :3]
        if ok[k] and information:
            W[k] = _rotation_information(clouds, i, j, T_ij, reg_cfg)
    return R, ok, W


def _smoothed_rotations(stream, t: np.ndarray, half_s: float = SMOOTH_HALF_S, taps: int = 5):
    """Tracker rotations (n, 3, 3) at times t (n,), averaged over t +- half_s (`taps` samples of the
    interpolated stream, rotation vectors about the central one), and whether all were valid (n,):
    at 250-1000 Hz this averages the samples' jitter down (it was as large as the change an offset of
    tens of milliseconds makes to slow motion); the average of a smooth motion's symmetric samples is
    its centre to second order, and a symmetric window shifts nothing in time."""
    T, v = _smoothed_poses(stream, t, half_s, taps)
    return T[:, :3, :3], v


def _smoothed_poses(stream, t: np.ndarray, half_s: float, taps: int = 5, max_gap: float | None = None):
    """Tracker poses (n, 4, 4) at times t (n,): the position at t, the rotation averaged over t +- half_s
    (_smoothed_rotations), and whether every tap was valid (n,) (max_gap: PoseStream.at's, None = its default)."""
    d = np.linspace(-half_s, half_s, taps)
    q = (np.asarray(t, float)[:, None] + d[None, :]).ravel()
    T, v = stream.at(q) if max_gap is None else stream.at(q, max_gap=max_gap)
    T = T.reshape(len(t), taps, 4, 4)
    R = T[:, :, :3, :3]
    c = R[:, taps // 2]
    rv = Rotation.from_matrix(np.einsum("nji,ntjk->ntik", c, R).reshape(-1, 3, 3)).as_rotvec().reshape(len(t), taps, 3)
    out = T[:, taps // 2].copy()
    out[:, :3, :3] = c @ Rotation.from_rotvec(rv.mean(axis=1)).as_matrix()
    return out, v.reshape(len(t), taps).all(axis=1)


def _sample_half_window(stream, samples: float) -> float:
    """+-this many of the stream's (median) sample intervals, at least SMOOTH_HALF_S (s)."""
    dt = np.diff(stream.t[stream.valid])
    dt = dt[dt > 0]
    return max(SMOOTH_HALF_S, samples * float(np.median(dt))) if len(dt) else SMOOTH_HALF_S


def _residuals(stream, t_i, t_j, R_tc: np.ndarray, R_meas: np.ndarray, offset: float) -> np.ndarray:
    """(k, 3) rotation vectors of R_pred^T R_meas with the tracker sampled at t + offset."""
    Ri, vi = _smoothed_rotations(stream, t_i + offset)
    Rj, vj = _smoothed_rotations(stream, t_j + offset)
    Ri, Rj = Ri @ R_tc, Rj @ R_tc
    R_pred = np.swapaxes(Ri, 1, 2) @ Rj
    r = Rotation.from_matrix(np.swapaxes(R_pred, 1, 2) @ R_meas).as_rotvec()
    r[~(vi & vj)] = np.nan
    return r


def _weighted(r: np.ndarray, L: np.ndarray) -> np.ndarray:
    """(k, 3) residuals whitened by L (k, 3, 3) (W = L^T L): |out|^2 = r^T W r."""
    return np.einsum("kij,kj->ki", L, r)


@dataclass
class OffsetFit:
    """fit_offset's answer: offset_s, sigma_s (the honest one: max of sigma_gn_s, the least-squares
    sigma from the parabola of _refine, and sigma_jackknife_s), keep (k,) bool (the pairs the final least squares used), halves_s (offsets of
    the first and the second half of the pairs in time)."""
    offset_s: float
    sigma_s: float
    sigma_gn_s: float
    keep: np.ndarray
    halves_s: tuple[float, float] | None = None
    sigma_jackknife_s: float | None = None
    halves_sigma_s: tuple[float, float] | None = None   # each half's own jackknife sigma (the depth's fit)


def _whitening(W: np.ndarray | None, k: int) -> np.ndarray:
    """(k, 3, 3) L with L^T L = W normalised so the typical pair weighs 1 (identity when W is None)."""
    if W is None:
        return np.tile(np.eye(3), (k, 1, 1))
    Wn = W / max(float(np.median(np.trace(W, axis1=1, axis2=2))) / 3, 1e-12)
    vals, vecs = np.linalg.eigh(Wn)
    return np.swapaxes(vecs * np.sqrt(np.clip(vals, 0, None))[:, None, :], 1, 2)


def _in_events(times: np.ndarray, events, guard: float) -> np.ndarray:
    """(n,) bool: tracker times within `guard` of a stream fault (scanmap.faults.FaultEvent)."""
    out = np.zeros(len(times), bool)
    for e in events:
        out |= (times >= e.t_start - guard) & (times <= e.t_end + guard)
    return out


class _Pairs:
    """Frame pairs of a fit (stamps t_i, t_j (k,), measured R_meas (k, 3, 3), whitening L (k, 3, 3))
    with their residual norms precomputed on a 1 ms lattice of offsets over +-reach_s (one stream
    lookup: the stream's interpolation is rebuilt per lookup, and every fit of subsets, halves and
    jackknife blocks reads the same table). NaN where the stream is invalid or in a fault event."""

    STEP_S = 0.001

    def __init__(self, stream, t_i, t_j, R_tc, R_meas, L, events, guard: float, reach_s: float):
        n = int(round(reach_s / self.STEP_S))
        self.lattice = np.arange(-n, n + 1) * self.STEP_S
        k = len(t_i)
        ti = (np.asarray(t_i, float)[None, :] + self.lattice[:, None]).ravel()
        tj = (np.asarray(t_j, float)[None, :] + self.lattice[:, None]).ravel()
        m = len(self.lattice)
        r = _weighted(_residuals(stream, ti, tj, R_tc, np.tile(R_meas, (m, 1, 1)), 0.0), np.tile(L, (m, 1, 1)))
        if events:
            r[_in_events(ti, events, guard) | _in_events(tj, events, guard)] = np.nan
        self.norms = np.linalg.norm(r, axis=1).reshape(m, k)

    def on_lattice(self, o: float) -> float:
        return float(np.round(o / self.STEP_S) * self.STEP_S)

    def table(self, sel, offsets) -> np.ndarray:
        """(len(offsets), k) residual norms at offsets (rounded to the lattice) of the pairs sel."""
        idx = np.clip(np.round((np.asarray(offsets, float) - self.lattice[0]) / self.STEP_S).astype(int), 0,
                      len(self.lattice) - 1)
        return self.norms[idx][:, sel]


def _robust_min(P: _Pairs, sel: np.ndarray, search_s: float) -> tuple[float, float]:
    """Offset minimising the truncated cost sum(min(r, cap)^2) over +-search_s (a pair that is faulted
    or invalid at an offset costs the cap there, so faults near some pairs cannot pull the minimum to
    the offsets where those pairs drop out), and the cap (rad)."""
    grid = np.arange(-search_s, search_s + 1e-9, 0.004)
    tab = P.table(sel, grid)
    cap = np.radians(0.3)
    for _ in range(3):
        b = int(np.argmin(np.sum(np.minimum(np.nan_to_num(tab, nan=cap), cap) ** 2, axis=1)))
        row = tab[b][np.isfinite(tab[b])]
        cap = max(4.0 * float(np.median(row)) if len(row) else cap, np.radians(0.05))
    return float(grid[b]), cap


def _refine(P: _Pairs, sel: np.ndarray, o0: float, cap: float, half_s: float | None = None):
    """Least-squares offset near o0 and its sigma over the pairs clean and inlying (residual <= cap) all
    across o0 +- half_s. The summed squares over that window are fitted with a parabola a o^2 + b o + c:
    the offset is its vertex and sigma^2 = s^2 / a (a = sum |d r / d offset|^2, s^2 the scatter per
    degree of freedom). A parabola over +-12 ms, not a difference quotient, because the stream's jitter
    makes the cost rough on the scale of a sample (a 2 ms difference quotient of a 1000 Hz stream read
    the jitter as signal and gave sigmas 30 times too small). Returns (offset, sigma, kept (k,) bool over
    sel's pairs)."""
    half_s = REFINE_HALF_S if half_s is None else half_s
    keep = np.zeros(int(np.count_nonzero(sel)), bool)
    o = o0
    for _ in range(2):          # recentre once if the vertex lies off the window's centre
        o = P.on_lattice(o)
        grid = o + np.arange(-half_s, half_s + 1e-9, P.STEP_S)
        tab = P.table(sel, grid)
        keep = np.all(np.isfinite(tab), axis=0) & (tab[len(grid) // 2] <= cap)
        if keep.sum() < 3:
            return o0, np.inf, keep
        c = np.sum(tab[:, keep] ** 2, axis=1)
        qa, qb, _ = np.polyfit(grid - o, c, 2)
        if qa <= 0:
            return o0, np.inf, keep
        vertex = float(np.clip(-qb / (2 * qa), -half_s, half_s))
        o = o + vertex
        if abs(vertex) < half_s / 2:
            break
    s2 = float(np.min(c)) / max(3 * int(keep.sum()) - 1, 1)
    return o, float(np.sqrt(s2 / qa)), keep


def _fit(P: _Pairs, sel: np.ndarray, search_s: float):
    """(offset, least-squares sigma, kept (k,) bool) of the pairs sel (bool mask)."""
    o0, cap = _robust_min(P, sel, search_s)
    o, sigma, keep_sel = _refine(P, sel, o0, cap)
    keep = np.zeros(len(sel), bool)
    keep[np.flatnonzero(sel)[keep_sel]] = True
    if abs(o0) >= search_s - 0.004:
        sigma = np.inf           # at the edge of the search: no minimum inside
    return o, sigma, keep


def fit_offset(stream, t_i, t_j, R_tc, R_meas, search_s: float = 0.1, W: np.ndarray | None = None,
               events=(), guard_s: float = 0.03, blocks: int = 5) -> OffsetFit:
    """The offset that matches measured relative rotations R_meas (k, 3, 3) of frames stamped t_i, t_j
    (k,) to the stream's, with residuals weighted by W (k, 3, 3) (None = equal) and the stream's fault
    events (scanmap.faults.FaultEvent, tracker time) masked. OffsetFit.sigma_s is the larger of the
    least-squares sigma and the delete-a-block jackknife over `blocks` stretches of time (what the
    scatter of independent stretches shows, faults the model does not know included); halves_s are the
    offsets of the first and the second half of the pairs on their own. sigma is inf when the motion
    cannot tell."""
    order = np.argsort(t_i, kind="stable")
    P = _Pairs(stream, np.asarray(t_i, float)[order], np.asarray(t_j, float)[order], R_tc, R_meas[order],
               _whitening(None if W is None else W[order], len(t_i)), list(events), guard_s,
               search_s + 2 * REFINE_HALF_S + 0.002)
    k = len(order)
    every = np.ones(k, bool)
    o, sigma_gn, keep = _fit(P, every, search_s)
    out = OffsetFit(o, sigma_gn, sigma_gn, np.zeros(k, bool))
    out.keep[order] = keep
    if not np.isfinite(sigma_gn):
        out.sigma_s = np.inf
        return out
    half = np.arange(k) < k // 2
    out.halves_s = (_fit(P, half, search_s)[0], _fit(P, ~half, search_s)[0])
    nb = min(blocks, k // 4)
    if nb >= 3:
        block = np.arange(k) * nb // k
        loo = np.array([_fit(P, block != b, search_s)[0] for b in range(nb)])
        out.sigma_jackknife_s = float(np.sqrt((nb - 1) / nb * np.sum((loo - loo.mean()) ** 2)))
        out.sigma_s = max(sigma_gn, out.sigma_jackknife_s)
    return out


# ------------------------------------------------------------------ the depth's own estimate

DEPTH_STEP_S = 0.004       # the depth consistency is evaluated on this grid of offsets
DEPTH_TAU_M = 0.01         # point-to-plane residuals are truncated here (another surface, a flying pixel)
DEPTH_RADIUS_M = 0.05      # a point has a correspondence within this distance
DEPTH_POINTS = 600         # points of the source frame of a pair
DEPTH_REQUERY = 5          # correspondences are found anew every this many grid offsets (_pair_cost)
DEPTH_CONTRAST_S = 0.048    # the cost this far from the minimum ...
DEPTH_MIN_CONTRAST = 0.05  # ... must exceed the minimum's by this share (seeds 621-630: 11-34 %, a still camera 0.1-2 %)
# the rotation fit on few pairs: 13 pairs of a 30-frame session (simulate --seed 4) gave -31 ms with a
# jackknife sigma of 3.5 ms (true 0), their halves 16 ms apart; the depth needs as many clean pairs
ROTATION_MIN_PAIRS = 20
DEPTH_MIN_CLEAN = 20       # pairs clean over the whole search needed (seeds 621-630: 136-162 of 157-216)
DEPTH_MAX_GAP = 8       # frame pairs up to this many frames apart (the velocity must change between them)
# pairs outside step segments needed to leave the step segments out (_outside_steps): 2.5 DEPTH_MIN_CLEAN, as
# 60-75 % of the pairs are clean over the whole search (seed 909: 229 of 320)
STEP_FREE_PAIRS = 50
DEPTH_PAIRS_PER_FRAME = 4  # at most this many pairs a frame (80-frame sims: 3.1-4.8 healthy ones; TUM 7.7)
DEPTH_FIT_HALF_S = 0.04    # the cost's minimum: a parabola through +-this (10 grid steps; chosen on s7's seeds 705-798)
# the depth reads the tracker's rotation averaged over +-this many sample intervals (at least +-SMOOTH_HALF_S):
# at 30-60 Hz a sample's rotation jitter (0.02-0.03 deg, times a range of metres) moved the estimate by a
# spread of ~3 ms (seed 5930, 30 Hz: -6.0 ms); the window is symmetric, so it shifts nothing in time
DEPTH_SMOOTH_SAMPLES = 2.0


@dataclass
class DepthCurve:
    """The depth consistency of healthy frame pairs at their tracker poses (the stream read at frame
    time + offset): cost (n_offsets, n_pairs) mean truncated squared point-to-plane residual of the
    pair's source points against its target frame, nan where the stream is invalid or in a fault at
    that offset; offsets (n_offsets,); pair_t (n_pairs,) the pairs' times (for blocks and halves)."""

    offsets: np.ndarray
    cost: np.ndarray
    pair_t: np.ndarray


def _depth_pairs(priors, clouds, max_gap: int = DEPTH_MAX_GAP,
                 per_frame: float | None = None) -> list[tuple[int, int]]:
    """Healthy frame pairs with clouds, gaps 1 to max_gap, one segment; at most per_frame times the frames
    (spread evenly over every gap and the session): a pair costs the same at any length of session,
    and the healthy share grows with it (seed 7: 292 pairs of 80 frames, 884 of 160, 3x the time)."""
    have = np.array([c is not None and len(c.points) >= 50 for c in clouds])
    ok = priors.healthy & have
    pairs = [(i, i + k) for k in range(1, max_gap + 1) for i in range(len(ok) - k)
             if ok[i] and ok[i + k] and priors.segment[i] == priors.segment[i + k]]
    pairs = _outside_steps(priors, pairs)
    budget = int((DEPTH_PAIRS_PER_FRAME if per_frame is None else per_frame) * len(ok))
    if len(pairs) > budget:
        pairs = [pairs[int(q)] for q in np.linspace(0, len(pairs) - 1, budget).round()]
    return pairs


def _outside_steps(priors, pairs: list[tuple[int, int]]) -> list[tuple[int, int]]:
    """The pairs outside the segments an unreturned step began, when at least STEP_FREE_PAIRS are (else
    all). A step that is an offset of the solution about the moving tracker (the simulator's "device"
    kind) turns every relative pose inside it by the step's rotation: seed 909's step of 53 mm / 0.22 deg
    put its segment's own minimum at 61 ms for a true 47 ms, and the whole at 51 ms (its other segments
    48 ms; without the step segments 48.7 ms, and seed 985 25.6 for a true 27.1, where all gave 23.1).
    Which kind a step is (that or a change of tracking frame, rigid inside) the stream cannot tell, so
    the time offset reads the tracker where it is not in a step."""
    cause = getattr(priors, "segment_cause", None)
    if cause is None:
        return pairs
    free = [p for p in pairs if cause(int(priors.segment[p[0]])) != "step"]
    return free if len(free) >= STEP_FREE_PAIRS else pairs


def _pair_cost(tree, cloud_j, src: np.ndarray, T_ji: np.ndarray) -> np.ndarray:
    """(n_off,) mean truncated squared point-to-plane residual of src (n, 3) moved by each T_ji
    (n_off, 4, 4) (consecutive offsets) against cloud_j (its k-d tree `tree`), nan where fewer than 50
    points have a correspondence. Correspondences are found only at anchors DEPTH_REQUERY offsets apart
    (the k-d tree was most of the depth's time); between two anchors the cost blends the residuals to
    both anchors' tangent planes, linearly in the offset (residuals to fixed planes are linear in T: one
    product (n * n_anchor, 13) @ (13, n_off)). Between anchors a point moves by the pair's relative
    motion over DEPTH_REQUERY grid steps (millimetres), along the surface it touches; with one anchor's
    planes for a whole block the cost had a ripple of the block's period (up to 11 % near its minimum)."""
    n_off, m = len(T_ji), DEPTH_REQUERY
    pos = np.arange(m // 2, n_off, m) if n_off > m // 2 else np.array([n_off // 2])   # the anchors' offsets
    T_a = T_ji[pos]
    q = (src @ np.swapaxes(T_a[:, :3, :3], 1, 2) + T_a[:, None, :3, 3]).transpose(1, 0, 2)   # (n, n_a, 3), point-major
    dist, nn = tree.query(q.reshape(-1, 3), distance_upper_bound=DEPTH_RADIUS_M)
    hit = np.isfinite(dist)
    nn = np.where(hit, nn, 0)
    N, P = cloud_j.normals[nn], cloud_j.points[nn]                                # (n * n_a, 3)
    S = np.repeat(src, len(pos), axis=0)
    A = np.concatenate([(N[:, :, None] * S[:, None, :]).reshape(-1, 9), N, -(N * P).sum(axis=1, keepdims=True)], axis=1)
    B = np.concatenate([T_ji[:, :3, :3].reshape(n_off, 9), T_ji[:, :3, 3], np.ones((n_off, 1))], axis=1).T
    hit = hit.reshape(len(src), len(pos))
    # each offset between anchors a0 and a0 + 1: weights 1 - w and w (the nearest anchor's alone outside)
    x = np.clip((np.arange(n_off) - pos[0]) / m, 0, len(pos) - 1)
    a0 = np.minimum(np.floor(x).astype(int), len(pos) - 1)
    a1 = np.minimum(a0 + 1, len(pos) - 1)
    w = x - a0
    r0, r1 = _anchor_residuals(A.reshape(len(src), len(pos), 13), B, a0, a1)
    h0, h1 = hit[:, a0] * (1 - w), hit[:, a1] * w
    num = (h0 * np.minimum(r0 ** 2, DEPTH_TAU_M ** 2) + h1 * np.minimum(r1 ** 2, DEPTH_TAU_M ** 2)).sum(axis=0)
    n_hit = (h0 + h1).sum(axis=0)
    return np.where(n_hit >= 50, num / np.maximum(n_hit, 1e-12), np.nan)


def _anchor_residuals(A: np.ndarray, B: np.ndarray, a0: np.ndarray, a1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The residuals (n, n_off) of each point at each offset to the planes of the anchors a0 (n_off,) and
    a1 (n_off,): A (n, n_anchor, 13) the points' plane rows at each anchor, B (13, n_off) the offsets'
    motions. Only the two anchors an offset blends (about 2 DEPTH_REQUERY offsets an anchor), not
    every anchor at every offset, which was 5x the products and most of _pair_cost's time after the
    k-d tree (6000 x 13 by 13 x 51 a pair)."""
    r0 = np.empty((A.shape[0], B.shape[1]))
    r1 = np.empty_like(r0)
    for a in np.unique(np.concatenate([a0, a1])):
        cs = np.flatnonzero((a0 == a) | (a1 == a))
        r = A[:, a] @ B[:, cs]
        m0, m1 = a0[cs] == a, a1[cs] == a
        r0[:, cs[m0]], r1[:, cs[m1]] = r[:, m0], r[:, m1]
    return r0, r1


def depth_curve(session, priors, clouds, pc, search_s: float) -> DepthCurve | None:
    """The consistency of the healthy frame pairs (_depth_pairs: gaps 1 to DEPTH_MAX_GAP, one segment, a
    budget a frame) as a function of the offset over +-search_s. An offset error dt moves each frame by
    its velocity times dt (and turns it by its angular velocity times dt, which the range multiplies):
    pairs whose motion differs disagree by the difference, so the depth sees the offset through
    translation as well as rotation (the rotation-only fit has sigmas of 5-20 ms on slow 5 fps motion).
    The stream's rotation is read averaged over +-DEPTH_SMOOTH_SAMPLES sample intervals (_smoothed_poses),
    and an offset whose window reaches a stream fault is masked like one inside it."""
    from scipy.spatial import cKDTree

    from .poses import analyse_stream

    pairs = _depth_pairs(priors, clouds)
    if len(pairs) < 5:
        return None
    corrected, events = analyse_stream(session.poses, pc, priors.referenced)[:2]
    offsets = np.arange(-search_s, search_s + 1e-9, DEPTH_STEP_S)
    frames = sorted({i for p in pairs for i in p})
    col = {f: k for k, f in enumerate(frames)}
    ts = (priors.t[frames][None, :] + offsets[:, None]).ravel()
    half_s = _sample_half_window(corrected, DEPTH_SMOOTH_SAMPLES)
    T_tr, valid = _smoothed_poses(corrected, ts, half_s, max_gap=pc.max_pose_gap_s)
    T = (T_tr @ session.T_tracker_camera).reshape(len(offsets), len(frames), 4, 4)
    bad = (~valid | _in_events(ts, events, pc.guard_s + half_s)).reshape(len(offsets), len(frames))
    trees: dict[int, cKDTree] = {}
    cost = np.full((len(offsets), len(pairs)), np.nan)
    for k, (i, j) in enumerate(pairs):
        good = np.flatnonzero(~(bad[:, col[i]] | bad[:, col[j]]))   # the others stay nan: not queried
        if not len(good):
            continue
        if j not in trees:
            trees[j] = geometry.kd_tree(clouds[j].points)
        p = clouds[i].points
        src = p if len(p) <= DEPTH_POINTS else p[np.linspace(0, len(p) - 1, DEPTH_POINTS).astype(int)]
        cost[good, k] = _pair_cost(trees[j], clouds[j], src, np.linalg.inv(T[good, col[j]]) @ T[good, col[i]])
    return DepthCurve(offsets, cost, 0.5 * (priors.t[[p[0] for p in pairs]] + priors.t[[p[1] for p in pairs]]))


def _depth_fit(curve: DepthCurve, sel: np.ndarray, min_clean: int = DEPTH_MIN_CLEAN) -> tuple[float, float]:
    """(offset, contrast) of the pairs sel: the minimum of their summed cost on
    the grid, refined as the vertex of a parabola through +-DEPTH_FIT_HALF_S (_vertex). Only pairs clean at every
    offset of the search count (a pair that drops out at some offsets, or costs a cap there, pulls the
    minimum to where it is clean: 16 ms on seed 623, and filling a faulted pair's cost with its worst put
    a 30-frame session 20 ms off with a 2.3 ms sigma); with fewer than min_clean of them the depth cannot
    tell (nan). contrast: how much more the pairs cost DEPTH_CONTRAST_S
    away from the minimum (share of the minimum). nan offset: no minimum inside the search."""
    c = curve.cost[:, sel]
    clean = np.all(np.isfinite(c), axis=0)
    if clean.sum() < min_clean:
        return np.nan, 0.0
    total = np.sum(c[:, clean], axis=1)
    b = int(np.argmin(total))
    if b < 3 or b > len(total) - 4:
        return np.nan, 0.0
    d = np.abs(curve.offsets - curve.offsets[b])
    ring = (d >= DEPTH_CONTRAST_S - 0.0041) & (d <= DEPTH_CONTRAST_S + 0.0041)
    contrast = float(np.mean(total[ring]) / total[b] - 1) if ring.any() and total[b] > 0 else 0.0
    return _vertex(curve.offsets, total, b), contrast


def _vertex(offsets: np.ndarray, total: np.ndarray, b: int, rounds: int = 3) -> float:
    """The vertex of a least-squares parabola through the summed cost total (n,) over +-DEPTH_FIT_HALF_S
    of the offsets (n,), centred on the grid point nearest the last vertex (first: the lowest point b).
    The cost's floor is jagged at the grid's scale (5-10 % between neighbouring offsets on clutter and
    slow motion, alike in every block of pairs, so the jackknife does not see it): the lowest point and
    a parabola through +-3 of them wandered over the floor (seed 985: -44 ms for a true -25, outside
    both halves' -28 and -14), while the cost's rise over tens of ms places the minimum."""
    v = float(offsets[b])
    for _ in range(rounds):
        m = np.abs(offsets - offsets[b]) <= DEPTH_FIT_HALF_S + 1e-9
        qa, qb, _ = np.polyfit(offsets[m] - offsets[b], total[m], 2)
        if qa <= 0:
            return v
        v = float(offsets[b] + np.clip(-qb / (2 * qa), -DEPTH_FIT_HALF_S, DEPTH_FIT_HALF_S))
        b = int(np.argmin(np.abs(offsets - v)))
    return v


def _depth_jackknife(curve: DepthCurve, sel: np.ndarray, rank: np.ndarray, blocks: int, min_clean: int) -> float:
    """Delete-a-block jackknife sigma of the depth's estimate from the pairs sel (bool), in `blocks`
    stretches of time (rank: the pairs' order in time); inf when a block's fit has no minimum."""
    idx = np.flatnonzero(sel)
    k = len(idx)
    if blocks < 3 or k < blocks:
        return np.inf
    block = np.empty(len(sel), int)
    block[idx[np.argsort(rank[idx], kind="stable")]] = np.arange(k) * blocks // k
    loo = np.array([_depth_fit(curve, sel & (block != b), min_clean)[0] for b in range(blocks)])
    if not np.all(np.isfinite(loo)):
        return np.inf
    return float(np.sqrt((blocks - 1) / blocks * np.sum((loo - loo.mean()) ** 2)))


def fit_depth_offset(curve: DepthCurve, blocks: int = 10) -> OffsetFit:
    """The offset at which the healthy frames' depth agrees best, its sigma (delete-a-block jackknife over
    `blocks` stretches of time: the depth's misfit is not a likelihood whose curvature would give one;
    10 blocks, 9 degrees of freedom: with 5 the sigma that scales _decide's halves test was itself
    uncertain by a third, and halves 7-9 ms apart read as disagreeing at 1.2 ms), the offsets of the first
    and the second half of the pairs and each half's own jackknife sigma (over half the blocks: a half
    whose cost barely rises tells little, and its distance from the other is no disagreement; seed 985's
    second half rose 9 % over 50 ms and sat 50 ms from the first). sigma inf: no minimum inside, or one
    the motion does not reveal (contrast below DEPTH_MIN_CONTRAST: a still camera's curve is the
    stream's jitter, whose blocks can agree by chance)."""
    k = curve.cost.shape[1]
    order = np.argsort(curve.pair_t, kind="stable")
    rank = np.empty(k, int)
    rank[order] = np.arange(k)
    o, contrast = _depth_fit(curve, np.ones(k, bool))
    out = OffsetFit(o, np.inf, np.inf, np.ones(k, bool))
    if not np.isfinite(o) or contrast < DEPTH_MIN_CONTRAST:
        return out
    half = rank < k // 2
    out.halves_s = (_depth_fit(curve, half, DEPTH_MIN_CLEAN // 2)[0], _depth_fit(curve, ~half, DEPTH_MIN_CLEAN // 2)[0])
    nb = min(blocks, k // 4)
    sigma = _depth_jackknife(curve, np.ones(k, bool), rank, nb, DEPTH_MIN_CLEAN)
    if np.isfinite(sigma):
        out.sigma_jackknife_s = sigma
        out.sigma_s = out.sigma_gn_s = max(sigma, DEPTH_STEP_S / np.sqrt(12))
        out.halves_sigma_s = tuple(max(_depth_jackknife(curve, h, rank, nb // 2, DEPTH_MIN_CLEAN // 4),
                                       DEPTH_STEP_S / np.sqrt(12)) for h in (half, ~half))
    if out.halves_s is not None and not np.all(np.isfinite(out.halves_s)):
        out.halves_s = None
    return out


def _candidate_pairs(priors, clouds, limit: int) -> list[tuple[int, int]]:
    """Frame pairs (gaps 1 and 2) of healthy frames with clouds in one segment, at most `limit`,
    spread evenly over the session."""
    have = np.array([c is not None and len(c.points) >= 50 for c in clouds])
    ok = priors.healthy & have
    pairs = sorted((i, i + k) for k in (1, 2) for i in range(len(ok) - k)
                   if ok[i] and ok[i + k] and priors.segment[i] == priors.segment[i + k])
    if len(pairs) > limit:
        pairs = [pairs[int(q)] for q in np.linspace(0, len(pairs) - 1, limit).round()]
    return pairs


def _halves_tolerance(fit: OffsetFit, pc) -> float:
    """How far apart the two halves' offsets may be: time_offset_halves_tol_s, or a multiple of the sd
    of their difference: from the halves' own sigmas where the fit has them (the depth; 4 of them: each
    is a jackknife of 5 blocks, 4 degrees of freedom, whose 99 % quantile is 4.6 sd; on 27 cached depth
    curves the halves were up to 3.2 of their sd apart), else from the whole's (a half has ~sqrt(2) of
    it: 6 sigma). The whole's sigma is no measure of the halves: a half whose cost barely rises is far
    from the other by chance (seed 985: 50 ms, 31 ms its own sigma), and two sharp halves 20 ms apart
    inflate the whole's jackknife until 6 of it covers them."""
    if fit.halves_sigma_s is not None and np.all(np.isfinite(fit.halves_sigma_s)):
        return max(pc.time_offset_halves_tol_s, 4 * float(np.hypot(*fit.halves_sigma_s)))
    return max(pc.time_offset_halves_tol_s, 6 * fit.sigma_s)


def _decide(out: TimeOffset, fit: OffsetFit, pc) -> TimeOffset:
    """Apply the estimate only when the motion reveals it (sigma within time_offset_max_sigma_s) and the
    two halves agree."""
    out.estimate_s, out.pairs = fit.offset_s, int(fit.keep.sum())
    out.sigma_s = fit.sigma_s if np.isfinite(fit.sigma_s) else None
    out.halves_s = list(fit.halves_s) if fit.halves_s else None
    if not np.isfinite(fit.sigma_s) or fit.sigma_s > pc.time_offset_max_sigma_s:
        out.status = "not observable"
        out.notes.append("the motion does not reveal the camera-tracker time offset (too little change of "
                         "rotation between frames, or stretches that disagree); it stays 0")
    elif fit.halves_s is None or abs(fit.halves_s[0] - fit.halves_s[1]) > _halves_tolerance(fit, pc):
        out.status = "halves disagree"
        h = "not enough pairs for two halves" if fit.halves_s is None else \
            f"{1000 * fit.halves_s[0]:.1f} vs {1000 * fit.halves_s[1]:.1f} ms"
        out.notes.append(f"the camera-tracker time offset of the two halves of the session disagree ({h}); "
                         "it stays 0")
    elif abs(fit.offset_s) >= pc.time_offset_min_s:
        # observable and consistent: the estimate is the best guess even when it is within 3 sigma of
        # 0 (an uncorrected 15-40 ms cost registration 11-28 mm RMSE on fresh seeds 623-627)
        out.offset_s, out.status = fit.offset_s, "estimated, applied"
    else:
        out.status = "estimated, not significant"
    return out


def _near_edge(fit: OffsetFit, search_s: float) -> bool:
    """Is the whole's or a half's minimum missing, or nearer the search's end than the parabola's reach?"""
    lim = search_s - DEPTH_FIT_HALF_S
    return not (abs(fit.offset_s) <= lim and fit.halves_s is not None and max(map(abs, fit.halves_s)) <= lim)


def _bracketed_depth_fit(session, priors, clouds, pc) -> tuple[DepthCurve | None, OffsetFit | None]:
    """The depth's curve and fit (fit_depth_offset) over +-time_offset_search_s; where a minimum lies near
    the search's end (_near_edge), again over a grid reaching DEPTH_FIT_HALF_S beyond it, so that the
    parabola about a minimum near the end has support on both sides, and the minimum of a half whose
    cost is flatter than the whole's can lie past the end (seed 23066: -79.1 ms latency, the whole
    76.6 +- 2.0 ms, its first half no minimum inside +-100 ms: "halves disagree", and the rotation fit,
    sigma 16 ms, applied 72.9). The estimate itself must still lie within the search."""
    search_s = pc.time_offset_search_s
    curve = depth_curve(session, priors, clouds, pc, search_s)
    if curve is None:
        return None, None
    fit = fit_depth_offset(curve)
    if not _near_edge(fit, search_s):
        return curve, fit
    wide = depth_curve(session, priors, clouds, pc, search_s + DEPTH_FIT_HALF_S)
    fit = fit_depth_offset(wide)
    if not abs(fit.offset_s) <= search_s + DEPTH_STEP_S:
        fit.sigma_s = np.inf
    return wide, fit


def _depth_estimate(session, priors, clouds, pc) -> tuple[TimeOffset | None, TimeOffset | None]:
    """The depth's estimate (fit_depth_offset) when it is observable within time_offset_depth_max_sigma_s
    and its halves agree, else None; and, when it is less certain but still within time_offset_max_sigma_s,
    with halves that agree and 3 sigma away from 0, that estimate as a fallback for where the rotations
    cannot tell either (seed 1161: 60 ms +- 15 ms, halves 62 and 64 ms, for a true 57 ms, where the
    rotations were not observable and 0 was 57 ms off)."""
    curve, fit = _bracketed_depth_fit(session, priors, clouds, pc)
    if curve is None:
        return None, None
    out = TimeOffset(method="depth")
    _decide(out, fit, pc)
    out.pairs = int(curve.cost.shape[1])
    if out.status not in ("estimated, applied", "estimated, not significant"):
        return None, None
    out.notes = []
    if fit.sigma_s <= pc.time_offset_depth_max_sigma_s:
        return out, None
    if abs(fit.offset_s) < 3 * fit.sigma_s:
        return None, None       # this uncertain and not clearly off 0: 0 is as good a guess
    out.notes.append(f"the camera-tracker time offset is uncertain: {1000 * fit.offset_s:.1f} ms +- "
                     f"{1000 * fit.sigma_s:.1f} ms (the depth; the rotations could not tell)")
    return None, out


def _rotation_estimate(session, priors, clouds, cfg: Config) -> TimeOffset:
    """The offset from the relative rotations of registered healthy frame pairs (fit_offset)."""
    pc = cfg.poses
    pairs = _candidate_pairs(priors, clouds, pc.time_offset_pairs)
    out = TimeOffset(method="rotation")
    if len(pairs) < 5:
        out.status = "too few healthy frame pairs"
        return out
    R_meas, reg_ok, W = measured_rotations(clouds, priors.T_world_camera, pairs, cfg.registration,
                                           pc.time_offset_weighted, pc.time_offset_icp_levels)
    p = np.array(pairs)[reg_ok]
    if len(p) < ROTATION_MIN_PAIRS:
        out.status = "too few frame pairs registered"
        out.notes.append(f"{len(p)} frame pairs registered, {ROTATION_MIN_PAIRS} needed for the camera-tracker "
                         "time offset; it stays 0")
        return out
    t = priors.t
    fit = fit_offset(session.poses, t[p[:, 0]], t[p[:, 1]], session.T_tracker_camera[:3, :3], R_meas[reg_ok],
                     pc.time_offset_search_s, W[reg_ok] if pc.time_offset_weighted else None,
                     events=priors.events, guard_s=pc.guard_s)
    return _decide(out, fit, pc)


def estimate_time_offset(session, priors, clouds, cfg: Config) -> TimeOffset:
    """Estimate the offset from healthy frame pairs of `session` (priors: pipelines.poses.PriorPoses at
    offset 0, whose stream events are masked in the fit; clouds: the registration clouds): the depth's
    consistency over the offset first (translation and rotation: errors within 4.3 ms on the 10 seeds
    621-630, where the rotation fit was 4-19 ms off on slow motion); where the depth cannot tell
    (no minimum, a sigma beyond time_offset_depth_max_sigma_s, halves that disagree), the relative
    rotations of registered frame pairs; where those cannot tell either, the depth's less certain
    estimate (_depth_estimate's fallback), if any."""
    fallback = None
    if cfg.poses.time_offset_depth:
        found, fallback = _depth_estimate(session, priors, clouds, cfg.poses)
        if found is not None:
            return found
    out = _rotation_estimate(session, priors, clouds, cfg)
    if fallback is not None and out.status not in ("estimated, applied", "estimated, not significant"):
        return fallback
    return out


def resolve_time_offset(session, priors, clouds, cfg: Config):
    """The priors at the configured offset ([poses] time_offset = "auto" | seconds) and its TimeOffset.
    session: the view the priors were built from (poses, frames, T_tracker_camera)."""
    from .poses import prior_poses

    setting = cfg.poses.time_offset
    if setting == "auto":
        info = estimate_time_offset(session, priors, clouds, cfg)
        for n in info.notes:
            warn(n)
    else:
        info = TimeOffset(offset_s=float(setting), status="configured")
    if info.offset_s != priors.time_offset_s:
        priors = prior_poses(session, cfg.poses, info.offset_s)
    return priors, info
