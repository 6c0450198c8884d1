"""Robot hand-eye and robot-world calibration with a tracker on the robot tool.

Solves ``T_base_tool_i @ X = Y @ T_vr_tracker_i`` for ``X = T_tool_tracker`` (the tracker on the tool)
and ``Y = T_base_vr`` (the tracking frame in the robot cell). Repeated readings at one station are
averaged first; a closed form (OpenCV) gives the start, a joint robust nonlinear refinement over both
unknowns gives the answer, and stations whose residual stays far above the others are dropped.
"""
from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from scanmap import geometry as g
from scanmap.errors import ScanmapError, warn
from scanmap.safeio import MAX_COORD_M

# stations whose rotations spread less than this (deg rms about either of the two main axes) are degenerate
MIN_ROTATION_SPREAD_DEG = 1.0
# evaluations of one refinement (scipy's count, the numerical Jacobian's 12 more per step not included):
# consistent stations converge in under 15 (tests, bench/eval_calib.py); one station metres off drags the
# closed form metres away and the robust fit crawls (scipy's default of 1200 took 5 s on 6 stations).
# 60 on 6 stations: 0.25-0.45 s CPU (idle to loaded machine), three refinements at most per calibration
MAX_REFINE_NFEV = 60
# stations given to OpenCV's hand-eye closed forms (their work grows with the square of the count)
MAX_HAND_EYE_STATIONS = 40
# stations set aside, at most, when the robust refinement does not converge with them (a typo, a reading
# in mm): each costs one more bounded refinement
MAX_GROSS_DROPS = 1

SAMPLES_HEADER = [
    "station",
    "robot_tx", "robot_ty", "robot_tz", "robot_qx", "robot_qy", "robot_qz", "robot_qw",
    "tracker_tx", "tracker_ty", "tracker_tz", "tracker_qx", "tracker_qy", "tracker_qz", "tracker_qw",
]

# OpenCV closed forms: robot-world (solve X and Y at once) and hand-eye (AX = XB on relative motions).
_ROBOT_WORLD = {"shah": "CALIB_ROBOT_WORLD_HAND_EYE_SHAH", "li": "CALIB_ROBOT_WORLD_HAND_EYE_LI"}
_HAND_EYE = {
    "park": "CALIB_HAND_EYE_PARK", "tsai": "CALIB_HAND_EYE_TSAI", "horaud": "CALIB_HAND_EYE_HORAUD",
    "andreff": "CALIB_HAND_EYE_ANDREFF", "daniilidis": "CALIB_HAND_EYE_DANIILIDIS",
}
CLOSED_FORM_METHODS = tuple(_ROBOT_WORLD) + tuple(_HAND_EYE)


@dataclass
class Samples:
    """Raw readings: ``station`` (m,) str, ``T_base_tool`` (m,4,4), ``T_vr_tracker`` (m,4,4)."""
    station: list[str]
    T_base_tool: np.ndarray
    T_vr_tracker: np.ndarray


@dataclass
class Stations:
    """Per-station averages; spreads are the largest deviation of one reading from the station mean."""
    station: list[str]
    T_base_tool: np.ndarray        # (n,4,4)
    T_vr_tracker: np.ndarray       # (n,4,4)
    n_readings: np.ndarray         # (n,) int
    spread_mm: np.ndarray          # (n,) tracker position spread of the readings
    spread_deg: np.ndarray         # (n,)


@dataclass
class HandEyeResult:
    T_tool_tracker: np.ndarray     # X (4,4)
    T_base_vr: np.ndarray          # Y (4,4)
    closed_form_method: str
    X_closed: np.ndarray
    Y_closed: np.ndarray
    station: list[str]
    residual_mm: np.ndarray        # (n,) per station, refined solution
    residual_deg: np.ndarray       # (n,)
    outlier: np.ndarray            # (n,) bool: excluded from the final solve
    spread_mm: np.ndarray
    spread_deg: np.ndarray
    n_readings: np.ndarray
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        inl = ~self.outlier
        return {
            "T_tool_tracker": self.T_tool_tracker.tolist(),
            "T_base_vr": self.T_base_vr.tolist(),
            "residual_mm": float(np.sqrt(np.mean(self.residual_mm[inl] ** 2))),
            "residual_deg": float(np.sqrt(np.mean(self.residual_deg[inl] ** 2))),
            "closed_form": {"method": self.closed_form_method, "T_tool_tracker": self.X_closed.tolist(),
                            "T_base_vr": self.Y_closed.tolist()},
            "n_stations": int(len(self.station)),
            "n_outliers": int(self.outlier.sum()),
            "per_station": [
                {"station": s, "residual_mm": float(rm), "residual_deg": float(rd), "outlier": bool(o),
                 "n_readings": int(n), "reading_spread_mm": float(sm), "reading_spread_deg": float(sd)}
                for s, rm, rd, o, n, sm, sd in zip(self.station, self.residual_mm, self.residual_deg,
                                                   self.outlier, self.n_readings, self.spread_mm,
                                                   self.spread_deg)
            ],
            "notes": list(self.notes),
        }


def parse_samples_csv(text: str, source: str = "samples") -> Samples:
    """Parse the hand-eye samples CSV (header ``SAMPLES_HEADER``); rows with NaN or bad numbers are skipped
    with a warning. Raises ScanmapError on a wrong header or no usable row."""
    try:
        rows = list(csv.reader(io.StringIO(text)))
    except csv.Error as exc:       # e.g. a field over csv's 128 KiB limit
        raise ScanmapError(f"{source}: not a readable CSV: {exc}") from None
    reader = iter(rows)
    try:
        header = [h.strip() for h in next(reader)]
    except StopIteration:
        raise ScanmapError(f"{source}: empty file") from None
    missing = [h for h in SAMPLES_HEADER if h not in header]
    if missing:
        # repr: a quote left open makes the header one field holding every line
        raise ScanmapError(f"{source}: header lacks column {missing[0]!r} (got {','.join(header)[:200]!r})")
    col = {h: header.index(h) for h in SAMPLES_HEADER}
    stations, vals = [], []
    for lineno, row in enumerate(reader, start=2):
        if not row or all(not c.strip() for c in row):
            continue
        try:
            v = [float(row[col[h]]) for h in SAMPLES_HEADER[1:]]
        except (ValueError, IndexError):
            warn(f"{source}:{lineno}: skipped malformed row {','.join(row)[:80]!r}")
            continue
        v = np.asarray(v)
        if not np.all(np.isfinite(v)) or np.abs(v[[0, 1, 2, 7, 8, 9]]).max() > MAX_COORD_M:
            warn(f"{source}:{lineno}: skipped row with a non-finite or absurd value")
            continue
        if np.abs(v[3:7]).max() < 1e-6 or np.abs(v[10:14]).max() < 1e-6:
            warn(f"{source}:{lineno}: skipped row with a zero quaternion")
            continue
        stations.append(row[col["station"]].strip())
        vals.append(v)
    if not vals:
        raise ScanmapError(f"{source}: no usable sample row")
    v = np.array(vals)
    T_base_tool = g.T_from_pose7(v[:, 0:3], v[:, 3:7])           # T_from_pose7 normalises
    T_vr_tracker = g.T_from_pose7(v[:, 7:10], v[:, 10:14])
    return Samples(stations, T_base_tool, T_vr_tracker)


def format_samples_csv(samples: Samples) -> str:
    """Inverse of parse_samples_csv."""
    t_r, q_r = g.pose7_from_T(samples.T_base_tool)
    t_v, q_v = g.pose7_from_T(samples.T_vr_tracker)
    lines = [",".join(SAMPLES_HEADER)]
    for s, a, b, c, d in zip(samples.station, t_r, q_r, t_v, q_v):
        lines.append(",".join([str(s)] + [f"{x:.9f}" for x in (*a, *b, *c, *d)]))
    return "\n".join(lines) + "\n"


def average_stations(samples: Samples, reject_mm: float | None = 2.0) -> Stations:
    """Average repeated readings per station (translation mean, Markley quaternion mean), in first-seen order.

    Readings farther than ``reject_mm`` from the station's median tracker position are dropped first (a jump
    during the reading) as long as most readings remain; the spread is measured before that."""
    rows: dict[str, list[int]] = {}          # one pass: a comparison per station was quadratic in the rows
    for i, s in enumerate(samples.station):
        rows.setdefault(s, []).append(i)
    order = list(rows)
    A, B, n, sm, sd = [], [], [], [], []
    for s in order:
        idx = np.array(rows[s])
        p = samples.T_vr_tracker[idx, :3, 3]
        dmed = np.linalg.norm(p - np.median(p, axis=0), axis=1)
        keep = idx
        if reject_mm is not None and len(idx) >= 3:
            ok = dmed <= reject_mm * 1e-3
            if ok.sum() > len(idx) // 2 and not ok.all():
                keep = idx[ok]
                warn(f"station {s}: dropped {int((~ok).sum())} of {len(idx)} readings more than "
                     f"{reject_mm} mm from the median")
        A.append(g.average_poses(samples.T_base_tool[keep]))
        Bm = g.average_poses(samples.T_vr_tracker[keep])
        B.append(Bm)
        _, d_rad = g.pose_error(np.broadcast_to(Bm, (len(idx), 4, 4)), samples.T_vr_tracker[idx])
        dp = np.linalg.norm(samples.T_vr_tracker[idx, :3, 3] - Bm[:3, 3], axis=1)
        n.append(len(keep))
        sm.append(1e3 * float(dp.max()))
        sd.append(math.degrees(float(np.max(d_rad))))
    return Stations(order, np.array(A), np.array(B), np.array(n), np.array(sm), np.array(sd))


def station_residuals(X: np.ndarray, Y: np.ndarray, T_base_tool: np.ndarray, T_vr_tracker: np.ndarray):
    """Measured tracker pose against the one predicted from the robot, ``Y^-1 A_i X``.

    Returns (dist_m (n,), angle_rad (n,)): tracker position error in the tracking frame and rotation angle."""
    P = g.invert(Y)[None] @ T_base_tool @ X[None]
    dist = np.linalg.norm(P[:, :3, 3] - T_vr_tracker[:, :3, 3], axis=1)
    ang = g.rotation_angle(np.swapaxes(T_vr_tracker[:, :3, :3], 1, 2) @ P[:, :3, :3])
    return dist, ang


def _cv_lists(T: np.ndarray):
    return [np.ascontiguousarray(R) for R in T[:, :3, :3]], [np.ascontiguousarray(t.reshape(3, 1)) for t in T[:, :3, 3]]


def closed_form(T_base_tool: np.ndarray, T_vr_tracker: np.ndarray, method: str = "shah"):
    """Closed-form X, Y with one of OpenCV's methods (``CLOSED_FORM_METHODS``).

    Robot-world methods solve ``cTw wTb = cTg gTb`` with camera = tracker, world = tracking frame,
    gripper = tool: cTw = inv(T_vr_tracker_i), gTb = inv(T_base_tool_i), wTb = inv(Y), cTg = inv(X).
    Hand-eye methods solve AX = XB for X (target = tracking frame) and average Y over the stations."""
    import cv2

    n = len(T_base_tool)
    if n < 3:
        raise ScanmapError(f"hand-eye needs at least 3 stations, got {n}")
    if method in _ROBOT_WORLD:
        Rw, tw = _cv_lists(g.invert(T_vr_tracker))
        Rb, tb = _cv_lists(g.invert(T_base_tool))
        R_bw, t_bw, R_gc, t_gc = cv2.calibrateRobotWorldHandEye(Rw, tw, Rb, tb,
                                                               method=getattr(cv2, _ROBOT_WORLD[method]))
        Y = g.invert(g.make_T(np.asarray(R_bw), np.asarray(t_bw).ravel()))
        X = g.invert(g.make_T(np.asarray(R_gc), np.asarray(t_gc).ravel()))
    elif method in _HAND_EYE:
        # OpenCV's hand-eye methods take every pair of stations (240 stations: 2.6 s, 2000: minutes); the
        # closed form is the refinement's start, so evenly spread stations are enough
        k = np.unique(np.linspace(0, n - 1, min(n, MAX_HAND_EYE_STATIONS)).round().astype(int))
        Rg, tg = _cv_lists(T_base_tool[k])
        Rt, tt = _cv_lists(g.invert(T_vr_tracker[k]))
        R_cg, t_cg = cv2.calibrateHandEye(Rg, tg, Rt, tt, method=getattr(cv2, _HAND_EYE[method]))
        X = g.make_T(np.asarray(R_cg), np.asarray(t_cg).ravel())
        Y = g.average_poses(T_base_tool @ X[None] @ g.invert(T_vr_tracker))
    else:
        raise ScanmapError(f"unknown closed-form method {method!r} (choose from {', '.join(CLOSED_FORM_METHODS)})")
    # re-orthonormalise: some OpenCV methods return slightly non-orthogonal rotations
    X = g.make_T(Rotation.from_matrix(X[:3, :3]).as_matrix(), X[:3, 3])
    Y = g.make_T(Rotation.from_matrix(Y[:3, :3]).as_matrix(), Y[:3, 3])
    if not (np.all(np.isfinite(X)) and np.all(np.isfinite(Y))):
        raise ScanmapError(f"closed form {method!r} failed (non-finite result); stations may be degenerate")
    return X, Y


def best_closed_form(T_base_tool, T_vr_tracker, methods=CLOSED_FORM_METHODS, sigma_m=3e-4, sigma_rad=math.radians(0.05)):
    """Try several closed forms; keep the one with the smallest median normalised residual (robust to one
    bad station). Returns (method, X, Y)."""
    best = None
    for m in methods:
        try:
            # a method that fails on degenerate input yields NaN (checked in closed_form): no numpy warning
            with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
                X, Y = closed_form(T_base_tool, T_vr_tracker, m)
        except Exception as exc:  # an OpenCV method failing on degenerate input must not stop the others
            warn(f"hand-eye closed form {m} failed: {exc}")
            continue
        d, a = station_residuals(X, Y, T_base_tool, T_vr_tracker)
        score = float(np.median((d / sigma_m) ** 2 + (a / sigma_rad) ** 2))
        if best is None or score < best[0]:
            best = (score, m, X, Y)
    if best is None:
        raise ScanmapError("every hand-eye closed form failed; check that the stations vary in rotation")
    return best[1], best[2], best[3]


def _unpack(x, X0, Y0):
    X = X0.copy()
    Y = Y0.copy()
    X[:3, :3] = Rotation.from_rotvec(x[0:3]).as_matrix() @ X0[:3, :3]
    X[:3, 3] = X0[:3, 3] + x[3:6]
    Y[:3, :3] = Rotation.from_rotvec(x[6:9]).as_matrix() @ Y0[:3, :3]
    Y[:3, 3] = Y0[:3, 3] + x[9:12]
    return X, Y


def refine(X0, Y0, T_base_tool, T_vr_tracker, sigma_m=3e-4, sigma_rad=math.radians(0.05),
           loss="soft_l1", f_scale=3.0, weights=None, max_nfev=MAX_REFINE_NFEV):
    """Joint nonlinear least squares over SE(3) x SE(3): residual = measured vs predicted tracker pose,
    translation / sigma_m and rotation vector / sigma_rad; a robust loss keeps one bad station from
    pulling the answer. The work is bounded: at most ``max_nfev`` evaluations of the ``(6n,)`` residual
    (plus the Jacobian's). Returns (X, Y, converged)."""
    Rm_T = np.swapaxes(T_vr_tracker[:, :3, :3], 1, 2)
    tm = T_vr_tracker[:, :3, 3]
    w = np.ones(len(T_base_tool)) if weights is None else np.asarray(weights, float)

    def fun(x):
        X, Y = _unpack(x, X0, Y0)
        P = g.invert(Y)[None] @ T_base_tool @ X[None]
        rt = (P[:, :3, 3] - tm) / sigma_m
        rr = Rotation.from_matrix(Rm_T @ P[:, :3, :3]).as_rotvec() / sigma_rad
        return (np.hstack([rt, rr]) * w[:, None]).ravel()

    sol = least_squares(fun, np.zeros(12), loss=loss, f_scale=f_scale, x_scale="jac", method="trf",
                        max_nfev=max_nfev)
    return (*_unpack(sol.x, X0, Y0), bool(sol.status > 0))


def check_rotation_spread(T_base_tool: np.ndarray, min_deg: float = MIN_ROTATION_SPREAD_DEG) -> None:
    """Raise ScanmapError unless the robot stations ``(n, 4, 4)`` turn about two independent axes.

    AX = YB is solvable only then: identical stations fit any X with zero residual, and rotations about
    one axis leave the tracker's offset along that axis unobservable."""
    R0 = T_base_tool[0, :3, :3]
    rv = Rotation.from_matrix(np.swapaxes(R0, 0, 1)[None] @ T_base_tool[:, :3, :3]).as_rotvec()
    s = np.degrees(np.linalg.svd(rv - rv.mean(axis=0), compute_uv=False)) / np.sqrt(len(rv))
    if s[0] < min_deg:
        raise ScanmapError(f"hand-eye: the robot stations have no rotation spread ({s[0]:.2f} deg rms); "
                           "the stations must turn the tool about two different axes")
    if s[1] < min_deg:
        raise ScanmapError(f"hand-eye: the robot stations rotate about one axis only (spread across it "
                           f"{s[1]:.2f} deg rms); turn the tool about a second axis too")


def _robust_fit(stations: Stations, cfg, sig_m: float, sig_r: float):
    """Closed form, then the refinement. When the refinement does not converge within its budget (a station
    metres off drags every closed form away and the robust fit crawls back), the station farthest from its
    prediction is set aside and the fit restarts without it, ``MAX_GROSS_DROPS`` times at most (and never
    more than a quarter of the stations); past that, a ScanmapError naming the worst station.
    Returns (method, X_closed, Y_closed, X, Y, dropped (n,) bool)."""
    A, B = stations.T_base_tool, stations.T_vr_tracker
    n = len(A)
    methods = CLOSED_FORM_METHODS if cfg.closed_form == "best" else (cfg.closed_form,)
    loss = "soft_l1" if cfg.robust else "linear"
    max_drop = min(MAX_GROSS_DROPS, n // 4) if cfg.robust and n >= 5 else 0
    dropped = np.zeros(n, bool)
    while True:
        keep = ~dropped
        if dropped.any():
            check_rotation_spread(A[keep])
        method, Xc, Yc = best_closed_form(A[keep], B[keep], methods, sig_m, sig_r)
        X, Y, ok = refine(Xc, Yc, A[keep], B[keep], sig_m, sig_r, loss=loss, f_scale=cfg.robust_scale)
        if ok:
            return method, Xc, Yc, X, Y, dropped
        d, a = station_residuals(X, Y, A, B)
        worst = int(np.argmax(np.where(dropped, -np.inf, np.hypot(d / sig_m, a / sig_r))))
        if dropped.sum() >= max_drop:
            raise ScanmapError(_no_convergence(stations, dropped, worst, d, a))
        dropped[worst] = True


def _no_convergence(stations: Stations, dropped, worst: int, d, a) -> str:
    aside = f" (set aside: station {', '.join(np.array(stations.station)[dropped])})" if dropped.any() else ""
    return (f"hand-eye: the refinement did not converge within {MAX_REFINE_NFEV} evaluations{aside}; station "
            f"{stations.station[worst]} is {1e3 * d[worst]:.0f} mm / {math.degrees(a[worst]):.1f} deg from its "
            "prediction: check the readings of the stations")


def _outliers(X, Y, A, B, cfg, sig_m: float, sig_r: float, notes: list) -> np.ndarray:
    """(n,) bool: stations whose residual stays far above the others' (robust fit, n >= 5)."""
    n = len(A)
    d, a = station_residuals(X, Y, A, B)
    z = np.hypot(d / sig_m, a / sig_r)
    # threshold: several times the typical residual, never below the absolute floor
    med = float(np.median(z))
    thr = max(cfg.outlier_factor * 1.4826 * med, math.hypot(cfg.outlier_mm * 1e-3 / sig_m, cfg.outlier_deg / cfg.sigma_deg))
    outlier = z > thr
    if outlier.sum() > max(1, n // 4):
        # too many to be outliers: the model or the data is wrong; keep all and say so
        notes.append(f"{int(outlier.sum())} of {n} stations exceed the outlier threshold; none excluded")
        outlier[:] = False
    elif n - outlier.sum() < 3:
        outlier[:] = False
    return outlier


def calibrate(stations: Stations, cfg) -> HandEyeResult:
    """Full hand-eye solve on averaged stations. ``cfg`` is a HandEyeConfig (scanmap.config)."""
    A, B = stations.T_base_tool, stations.T_vr_tracker
    n = len(A)
    if n < 3:
        raise ScanmapError(f"hand-eye needs at least 3 stations, got {n}")
    check_rotation_spread(A)
    sig_m = cfg.sigma_mm * 1e-3
    sig_r = math.radians(cfg.sigma_deg)
    notes = []
    method, Xc, Yc, X, Y, dropped = _robust_fit(stations, cfg, sig_m, sig_r)
    outlier = np.zeros(n, bool)
    if cfg.robust and n >= 5:
        outlier = _outliers(X, Y, A, B, cfg, sig_m, sig_r, notes) | dropped
    if outlier.any():
        inl = ~outlier
        X, Y, ok = refine(X, Y, A[inl], B[inl], sig_m, sig_r, loss="linear")
        if not ok:
            d, a = station_residuals(X, Y, A, B)
            raise ScanmapError(_no_convergence(stations, outlier, int(np.argmax(np.where(inl, d, -1))), d, a))
        for s, gross in zip(np.array(stations.station)[outlier], dropped[outlier]):
            notes.append(f"station {s} excluded as an outlier" + (
                " (the refinement did not converge with it)" if gross else ""))
    d, a = station_residuals(X, Y, A, B)
    for s, sm in zip(stations.station, stations.spread_mm):
        if sm > cfg.spread_warn_mm:
            notes.append(f"station {s}: readings spread {sm:.2f} mm (tracker moved or jumped during the reading)")
    return HandEyeResult(X, Y, method, Xc, Yc, list(stations.station), 1e3 * d, np.degrees(a), outlier,
                         stations.spread_mm, stations.spread_deg, stations.n_readings, notes)
