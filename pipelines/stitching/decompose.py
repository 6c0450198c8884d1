"""Relative camera motion from a homography, made metric and checked with the ToF depth.

Convention: H maps pixels of frame i to pixels of frame j; the motion (R, t) maps camera-i coordinates
into camera j, X_j = R X_i + t; n is the plane normal in camera i with n.X = d > 0 on the plane
(it points from the camera towards the plane, i.e. the plane faces the camera).

Why depth matters: a cell is not a plane. The RANSAC homography of a whole view mixes several
surfaces and its decomposition is off by degrees even with an oracle pick. Here the matches are
back-projected with the ToF depth, the dominant plane among them is found, the homography is re-fitted
on that plane's matches only and decomposed; each candidate's t/d is scaled by the plane distance
along its own normal, and the candidate that best reprojects the depth points of all matches is
taken (the measured normal, then the tracker, only break ties). The motion is then refined on all
matches with depth: PnP (depth-i points seen in j), then a joint fit of both images and both depth
maps weighted by their noise, which also gives a covariance. Finally the candidate nearest the
refined motion is reported as the decomposition's physical one.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .homography import check_homography, transfer_error


@dataclass
class Candidate:
    R: np.ndarray          # (3,3)
    t_over_d: np.ndarray   # (3,)
    n: np.ndarray          # (3,) in camera i


@dataclass
class MotionEstimate:
    """Result of :func:`estimate_motion`. R, t_m: X_j = R X_i + t_m (metres); None when it failed."""
    R: np.ndarray | None = None
    t_m: np.ndarray | None = None
    n: np.ndarray | None = None
    R_decomp: np.ndarray | None = None        # the chosen decomposition before depth refinement
    t_decomp_m: np.ndarray | None = None
    candidates: list[Candidate] = field(default_factory=list)
    visible: list[int] = field(default_factory=list)   # candidate indices passing the visibility test
    chosen: int = -1
    choice: str = ""       # "depth-motion", "depth-reprojection", "depth-normal", "tracker", "normal-facing", "single"
    chosen_initial: int = -1                  # the choice before the refined motion was known
    choice_initial: str = ""
    H_plane: np.ndarray | None = None
    n_plane: int = 0                          # matches on the plane used for H_plane
    n_depth: np.ndarray | None = None         # plane normal measured in the ToF depth (camera i)
    plane_d_m: float = float("nan")
    n_refine: int = 0                         # matches used by the PnP refinement
    refine_rms_px: float = float("nan")
    # R, t_m above: the joint fit if it ran, else the PnP refinement, else the decomposition
    R3: np.ndarray | None = None              # joint fit with both frames' depth (refine_joint)
    t3_m: np.ndarray | None = None
    n_3d: int = 0
    cov: np.ndarray | None = None             # (6,6) of [rotation vector (rad), t (m)] of the joint fit
    reason: str = ""

    @property
    def ok(self) -> bool:
        return self.R is not None and not self.reason

    @property
    def sigma_rotation_deg(self) -> float:
        """1-sigma of the rotation (largest axis) from the joint fit's covariance; nan without it."""
        if self.cov is None:
            return float("nan")
        return float(np.degrees(np.sqrt(max(np.linalg.eigvalsh(self.cov[:3, :3]).max(), 0.0))))

    @property
    def sigma_translation_mm(self) -> float:
        """1-sigma of t (largest axis) in mm from the joint fit's covariance; nan without it."""
        if self.cov is None:
            return float("nan")
        return float(1000 * np.sqrt(max(np.linalg.eigvalsh(self.cov[3:, 3:]).max(), 0.0)))


def backproject(xy: np.ndarray, depth_m: np.ndarray, K: np.ndarray, depth_kind: str = "radial",
                max_rel_spread: float = 0.03) -> tuple[np.ndarray, np.ndarray]:
    """3-D points in the camera frame for (n,2) undistorted pixel coordinates.

    depth_m (H,W) metres (<=0 invalid) is sampled at the nearest pixel. A pixel whose 3x3
    neighbourhood spans more than max_rel_spread of its depth is rejected: SIFT likes depth edges,
    and there ToF depth has flying pixels. Returns (X (n,3), ok (n,) bool).
    """
    h, w = depth_m.shape
    xy = np.asarray(xy, np.float64)
    u = np.clip(np.round(xy[:, 0]).astype(int), 0, w - 1)
    v = np.clip(np.round(xy[:, 1]).astype(int), 0, h - 1)
    # the 3x3 windows (n, 9), rows first; 0 outside the image and where the depth is not finite: read at
    # the matches only (a whole-image copy and pad a call was a third of the decomposition's time at 640 x 480)
    vv = v[:, None] + np.repeat(np.arange(-1, 2), 3)
    uu = u[:, None] + np.tile(np.arange(-1, 2), 3)
    inside = (vv >= 0) & (vv < h) & (uu >= 0) & (uu < w)
    win = np.asarray(depth_m[np.clip(vv, 0, h - 1), np.clip(uu, 0, w - 1)], np.float64)
    win = np.where(inside & np.isfinite(win), win, 0.0)
    z = win[:, 4]
    ok = (z > 0) & np.all(win > 0, axis=1)
    ok &= (win.max(axis=1) - win.min(axis=1)) <= max_rel_spread * np.maximum(z, 1e-9)
    ray = np.stack([(xy[:, 0] - K[0, 2]) / K[0, 0], (xy[:, 1] - K[1, 2]) / K[1, 1], np.ones(len(xy))], axis=1)
    if depth_kind == "radial":
        ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    return ray * z[:, None], ok


def fit_plane(X: np.ndarray, *, abs_tol_m: float = 0.01, rel_tol: float = 0.012, iters: int = 300,
              rng: np.random.Generator | None = None) -> tuple[np.ndarray, float, np.ndarray]:
    """Dominant plane among (n,3) points by RANSAC, refined by least squares on its inliers.

    The tolerance grows with range (ToF noise is ~1 % of range). Returns (normal (3,) oriented so
    normal.X = d > 0, d, inliers (n,) bool); inliers all False when n < 3.
    """
    n = len(X)
    if n < 3:
        return np.array([0.0, 0.0, 1.0]), 0.0, np.zeros(n, bool)
    rng = np.random.default_rng(0) if rng is None else rng
    tol = abs_tol_m + rel_tol * np.linalg.norm(X, axis=1)
    idx = rng.integers(0, n, size=(iters, 3))
    a, b, c = X[idx[:, 0]], X[idx[:, 1]], X[idx[:, 2]]
    nrm = np.cross(b - a, c - a)
    ln = np.linalg.norm(nrm, axis=1)
    good = ln > 1e-9
    nrm, a = nrm[good] / ln[good, None], a[good]
    if len(nrm) == 0:
        return np.array([0.0, 0.0, 1.0]), 0.0, np.zeros(n, bool)
    dist = np.abs(X @ nrm.T - np.sum(nrm * a, axis=1))       # (n, k)
    support = (dist <= tol[:, None]).sum(axis=0)
    best = int(np.argmax(support))
    inl = dist[:, best] <= tol
    for _ in range(2):
        if inl.sum() < 3:
            break
        c0 = X[inl].mean(axis=0)
        _, _, vt = np.linalg.svd(X[inl] - c0, full_matrices=False)
        normal = vt[2]
        d = float(normal @ c0)
        inl = np.abs(X @ normal - d) <= tol
    else:
        pass
    if inl.sum() >= 3:
        c0 = X[inl].mean(axis=0)
        normal = np.linalg.svd(X[inl] - c0, full_matrices=False)[2][2]
        d = float(normal @ c0)
    else:
        normal, d = nrm[best], float(nrm[best] @ a[best])
    if d < 0:
        normal, d = -normal, -d
    return normal, d, inl


def decompose(H: np.ndarray, K: np.ndarray, xy_i: np.ndarray, xy_j: np.ndarray
              ) -> tuple[list[Candidate], list[int]]:
    """cv2.decomposeHomographyMat + filterHomographyDecompByVisibleRefpoints.

    The visibility filter gets normalised (K^-1) coordinates: its test is n.x > 0 on rays.
    Returns (all candidates, indices of those keeping the points in front of both cameras).
    """
    import cv2
    _, Rs, ts, ns = cv2.decomposeHomographyMat(np.asarray(H, np.float64), np.asarray(K, np.float64))
    cands = [Candidate(np.asarray(R), np.asarray(t).ravel(), np.asarray(n).ravel()) for R, t, n in zip(Rs, ts, ns)]
    Kinv = np.linalg.inv(K)

    def norm(xy):
        p = np.hstack([np.asarray(xy, np.float64), np.ones((len(xy), 1))]) @ Kinv.T
        return (p[:, :2] / p[:, 2:3]).reshape(-1, 1, 2).astype(np.float32)

    vis = cv2.filterHomographyDecompByVisibleRefpoints(Rs, ns, norm(xy_i), norm(xy_j))
    visible = [] if vis is None else [int(v) for v in np.asarray(vis).ravel()]
    return cands, visible


def _rot_angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    c = (np.trace(Ra.T @ Rb) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def choose_candidate(cands: list[Candidate], visible: list[int], n_depth: np.ndarray | None,
                     R_prior: np.ndarray | None, *, ambiguity_deg: float = 5.0) -> tuple[int, str]:
    """Pick the physical decomposition among the visible ones.

    With a normal measured in the depth the candidate whose n agrees best wins; only if the two best
    agree within ambiguity_deg of each other does the tracker's rotation decide (so the choice, and
    hence the consistency figure, stays independent of the tracker whenever the depth can decide).
    Without depth: the tracker, else the normal facing the camera most (largest n_z).
    """
    pool = visible if visible else list(range(len(cands)))
    if not pool:
        return -1, ""
    if len(pool) == 1:
        return pool[0], "single"
    if n_depth is not None:
        ang = np.array([np.degrees(np.arccos(np.clip(cands[k].n @ n_depth, -1, 1))) for k in pool])
        order = np.argsort(ang)
        if ang[order[1]] - ang[order[0]] > ambiguity_deg or R_prior is None:
            return pool[int(order[0])], "depth-normal"
        pool = [pool[int(order[0])], pool[int(order[1])]]
    if R_prior is not None:
        err = [_rot_angle_deg(cands[k].R, R_prior) for k in pool]
        return pool[int(np.argmin(err))], "tracker"
    nz = [cands[k].n[2] for k in pool]
    return pool[int(np.argmax(nz))], "normal-facing"


def refine_pnp(X_i: np.ndarray, xy_j: np.ndarray, K: np.ndarray, R0: np.ndarray, t0: np.ndarray, *,
               threshold_px: float = 2.0, rounds: int = 3) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Refine X_j = R X_i + t by Levenberg-Marquardt on the reprojection of depth-i points in j.

    Inliers are re-selected each round with the current pose. Returns (R, t, inliers (n,) bool, rms px).
    """
    import cv2
    R, t = np.asarray(R0, np.float64), np.asarray(t0, np.float64).ravel()
    X = np.asarray(X_i, np.float64)
    uv = np.asarray(xy_j, np.float64)
    inl = np.zeros(len(X), bool)
    rms = float("nan")
    for _ in range(rounds):
        Xc = X @ R.T + t
        front = Xc[:, 2] > 1e-6
        proj = (Xc[:, :2] / np.where(front, Xc[:, 2], 1.0)[:, None]) * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
        err = np.linalg.norm(proj - uv, axis=1)
        inl = front & (err <= threshold_px)
        if inl.sum() < 6:
            return R, t, inl, float("nan")
        rvec, _ = cv2.Rodrigues(R)
        rvec, tvec = cv2.solvePnPRefineLM(X[inl].reshape(-1, 1, 3), uv[inl].reshape(-1, 1, 2), K, None,
                                          rvec.copy(), t.reshape(3, 1).copy())
        R, t = cv2.Rodrigues(rvec)[0], tvec.ravel()
        rms = float(np.sqrt(np.mean(err[inl] ** 2)))
    return R, t, inl, rms


def reprojection_errors(X_i: np.ndarray, xy_j: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """|project(R X_i + t) - xy_j| in pixels, (n,); inf for points behind camera j."""
    Xc = X_i @ R.T + t
    z = Xc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * Xc[:, 0] / z + K[0, 2]
        v = K[1, 1] * Xc[:, 1] / z + K[1, 2]
    e = np.hypot(u - xy_j[:, 0], v - xy_j[:, 1])
    return np.where(z > 1e-6, e, np.inf)


def _score(err: np.ndarray, cap_px: float = 20.0) -> float:
    """Robust reprojection score: mean of the errors capped at cap_px (wrong motions score high)."""
    return float(np.mean(np.minimum(err, cap_px))) if err.size else float("inf")


def pnp_ransac(X_i: np.ndarray, xy_j: np.ndarray, K: np.ndarray, threshold_px: float = 2.0,
               seed: int = 0) -> tuple[np.ndarray, np.ndarray] | None:
    """Motion from depth-i points seen in j alone (no homography): RANSAC P3P/SQPnP, or None."""
    import cv2
    if len(X_i) < 6:
        return None
    cv2.setRNGSeed(int(seed))
    ok, rvec, tvec, inl = cv2.solvePnPRansac(X_i.reshape(-1, 1, 3).astype(np.float64),
                                             xy_j.reshape(-1, 1, 2).astype(np.float64), K, None,
                                             iterationsCount=500, reprojectionError=float(threshold_px),
                                             confidence=0.999, flags=cv2.SOLVEPNP_SQPNP)
    if not ok or inl is None or len(inl) < 6:
        return None
    return cv2.Rodrigues(rvec)[0], tvec.ravel()


def refine_joint(xy_i: np.ndarray, xy_j: np.ndarray, X_i: np.ndarray, ok_i: np.ndarray, X_j: np.ndarray,
                 ok_j: np.ndarray, K: np.ndarray, R0: np.ndarray, t0: np.ndarray, *, sigma_px: float = 0.5,
                 sigma_range_m: float = 0.003, sigma_range_rel: float = 0.006, gate_px: float = 2.5
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int] | None:
    """Both frames' depth and both images at once: reprojection of depth-i points in j, of depth-j
    points in i, and the range of each transformed point against the other frame's measured range.

    Each residual is divided by its noise (pixels; ToF range noise grows with range), so the fit
    weighs the well-measured lateral directions against the noisy depth; the 6x6 covariance of
    [rotation vector, t] comes from the Gauss-Newton normal matrix. Returns (R, t, cov, n) or None.
    """
    import cv2
    R0 = np.asarray(R0, float)
    t0 = np.asarray(t0, float).ravel()
    e_ij = reprojection_errors(X_i, xy_j, K, R0, t0)
    e_ji = reprojection_errors((X_j - t0) @ R0, xy_i, K, R0.T, np.zeros(3))
    a = ok_i & (e_ij <= gate_px)
    b = ok_j & (e_ji <= gate_px)
    c = a & ok_j
    if a.sum() + b.sum() < 8:
        return None
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    Xa, ua = X_i[a], xy_j[a]
    Xb, ub = X_j[b], xy_i[b]
    Xc, rc = X_i[c], np.linalg.norm(X_j[c], axis=1)
    sr = sigma_range_m + sigma_range_rel * rc

    def proj(P):
        z = np.maximum(P[..., 2], 1e-6)
        return np.stack([fx * P[..., 0] / z + cx, fy * P[..., 1] / z + cy], -1)

    def res(R, t):
        # (m, 3, 3) rotations, (m, 3) translations -> (m, n) residuals: the Jacobian's 7 evaluations in one
        Rt = np.transpose(R, (0, 2, 1))
        r1 = (proj(Xa @ Rt + t[:, None]) - ua).reshape(len(R), -1) / sigma_px
        r2 = (proj((Xb - t[:, None]) @ R) - ub).reshape(len(R), -1) / sigma_px
        r3 = (np.linalg.norm(Xc @ Rt + t[:, None], axis=2) - rc) / sr
        return np.concatenate([r1, r2, r3], axis=1)

    # Gauss-Newton with Huber weights (IRLS) on a left perturbation R <- exp(dphi) R, t <- t + dt;
    # a forward-difference Jacobian of 6 columns is cheap at ~100 matches
    R, t = R0.copy(), t0.copy()
    eps = 1e-6
    d = np.eye(6) * eps
    dR = [cv2.Rodrigues(dk[:3])[0] for dk in d]     # the perturbations' rotations, made once
    for _ in range(6):
        Rs = np.array([R] + [r @ R for r in dR])
        rs = res(Rs, np.vstack([t, t + d[:, 3:]]))
        r = rs[0]
        J = np.ascontiguousarray(((rs[1:] - r) / eps).T)     # the layout the sums of J.T J were made in
        w = np.where(np.abs(r) <= 2.0, 1.0, 2.0 / np.maximum(np.abs(r), 1e-12))
        A = J.T @ (J * w[:, None])
        try:
            step = -np.linalg.solve(A, J.T @ (w * r))
        except np.linalg.LinAlgError:
            return None
        R = cv2.Rodrigues(step[:3])[0] @ R
        t = t + step[3:]
        if np.linalg.norm(step) < 1e-7:      # 0.1 um / 0.1 urad: converged
            break
    try:
        cov = np.linalg.inv(A)
    except np.linalg.LinAlgError:
        return None
    r = res(R[None], t[None])[0]
    dof = max(len(r) - 6, 1)
    s2 = max(float(np.sum(np.minimum(r ** 2, 4.0))) / dof, 1.0)
    return R, t, cov * s2, int(a.sum() + b.sum())


@dataclass
class MotionSettings:
    """How :func:`estimate_motion` works (StitchConfig's decomposition keys plus fixed thresholds)."""
    use_plane: bool = True              # re-fit the homography on the dominant depth plane's matches
    refine: bool = True                 # PnP / joint refinement on all matches with depth
    plane_min_matches: int = 12
    plane_threshold_px: float = 1.5
    refine_threshold_px: float = 2.0
    ambiguity_deg: float = 5.0          # candidate normals closer than this: the tracker breaks the tie
    seed: int = 0

    @classmethod
    def from_config(cls, cfg) -> "MotionSettings":
        """From a StitchConfig."""
        return cls(use_plane=cfg.use_depth_plane, refine=cfg.refine_with_depth, ambiguity_deg=cfg.ambiguity_deg,
                   seed=cfg.seed)


@dataclass
class PairMatches:
    """One pair's matches: xy_i, xy_j (m,2) all ratio-test matches in undistorted pixels, h_inliers
    (m,) bool the inliers of H, depth_i / depth_j (H,W) metres in the frames' undistorted pixel grids
    (None: no depth, then t stays up to scale)."""
    xy_i: np.ndarray
    xy_j: np.ndarray
    h_inliers: np.ndarray
    depth_i: np.ndarray | None = None
    depth_j: np.ndarray | None = None

    def __post_init__(self):
        self.xy_i = np.asarray(self.xy_i, np.float64)
        self.xy_j = np.asarray(self.xy_j, np.float64)
        self.h_inliers = np.asarray(self.h_inliers, bool)


def estimate_motion(H: np.ndarray, m: PairMatches, K: np.ndarray, size: tuple[int, int],
                    depth_kind: str = "radial", R_prior: np.ndarray | None = None,
                    settings: MotionSettings | None = None) -> MotionEstimate:
    """Metric relative motion of camera j w.r.t. camera i for one stitched pair (size = (width, height)).

    With depth, each candidate's t is scaled by the plane distance along its own normal and the
    candidate that best reprojects the depth-i points of all matches into j is chosen: this decides
    both the sign ambiguity and the twin solution without the tracker, and does not depend on the
    visibility test, which a noisy homography of a grazing plane (the floor) can fail for the true
    candidate. The tracker only breaks a tie. Without depth: rotation and the direction of t only.
    """
    s = MotionSettings() if settings is None else settings
    out = MotionEstimate()
    H_use, sel, X, okd = H, m.h_inliers, None, None
    if m.depth_i is not None:
        X, okd = backproject(m.xy_i, m.depth_i, K, depth_kind)
        H_use, sel = _plane_homography(H, m, X, okd, size, s, out)
    cands, visible = decompose(H_use, K, m.xy_i[sel], m.xy_j[sel])
    out.candidates, out.visible = cands, visible
    if not cands:
        out.reason = "decomposition failed"
        return out
    have_depth = X is not None and okd.sum() >= 6
    t_scaled: dict[int, np.ndarray] = {}
    if have_depth:
        t_scaled = _metric_translations(cands, X, sel & okd if (sel & okd).sum() >= 3 else okd)
    k, how = _choose(out, t_scaled, (X[okd], m.xy_j[okd]) if have_depth else None, K, R_prior, s)
    out.chosen, out.choice = k, how
    out.R_decomp, out.R, out.n = cands[k].R, cands[k].R, cands[k].n
    if not have_depth:
        return out
    if k not in t_scaled:
        out.reason = "plane distance along the chosen normal is not positive"
        return out
    out.t_decomp_m = out.t_m = t_scaled[k]
    if s.refine:
        _refine(out, X, okd, m, K, depth_kind, s)
        if out.n_refine:
            _relabel_candidate(out, cands, t_scaled)
    return out


def _plane_homography(H, m: PairMatches, X, okd, size, s: MotionSettings, out: MotionEstimate):
    """The homography re-fitted on the matches of the dominant depth plane (and the selection of
    matches it holds for), or (H, m.h_inliers) when there is no such plane. Sets out's plane fields."""
    import cv2
    if okd.sum() < 3:
        return H, m.h_inliers
    n_d, d_d, on_plane = fit_plane(X[okd], rng=np.random.default_rng(s.seed))
    plane_idx = np.flatnonzero(okd)[on_plane]
    out.n_depth, out.plane_d_m = n_d, d_d
    if not s.use_plane or len(plane_idx) < s.plane_min_matches:
        return H, m.h_inliers
    cv2.setRNGSeed(int(s.seed))
    pi, pj = m.xy_i[plane_idx], m.xy_j[plane_idx]
    Hp, mask = cv2.findHomography(pi.astype(np.float32), pj.astype(np.float32), cv2.RANSAC,
                                  float(s.plane_threshold_px), maxIters=2000, confidence=0.999)
    if Hp is None or mask is None:
        return H, m.h_inliers
    Hp = Hp / Hp[2, 2]
    pin = plane_idx[(mask.ravel() > 0) & (transfer_error(Hp, pi, pj) <= s.plane_threshold_px * 1.5)]
    if len(pin) < s.plane_min_matches or check_homography(Hp, *size):
        return H, m.h_inliers
    sel = np.zeros(len(m.xy_i), bool)
    sel[pin] = True
    out.H_plane, out.n_plane = Hp, int(len(pin))
    return Hp, sel


def _metric_translations(cands: list[Candidate], X: np.ndarray, use: np.ndarray) -> dict[int, np.ndarray]:
    """Each candidate's t scaled by the plane distance along its own normal (median over the points
    `use`); candidates whose plane would lie behind the camera get none."""
    out = {}
    for k, c in enumerate(cands):
        d = float(np.median(X[use] @ c.n))
        if d > 0 and np.isfinite(d):
            out[k] = c.t_over_d * d
    return out


def _choose(out: MotionEstimate, t_scaled: dict, depth_points, K, R_prior, s: MotionSettings) -> tuple[int, str]:
    """The candidate (of out.candidates) reprojecting the depth points best; depth_points: (X_i (n,3),
    xy_j (n,2)) of the matches with depth, or None. A near tie (tiny baseline) or no metric candidate
    goes to :func:`choose_candidate` (the measured normal, then the tracker)."""
    cands = out.candidates
    scores = {}
    if depth_points is not None:
        scores = {k: _score(reprojection_errors(*depth_points, K, cands[k].R, t)) for k, t in t_scaled.items()}
    if not scores:
        return choose_candidate(cands, out.visible, out.n_depth, R_prior, ambiguity_deg=s.ambiguity_deg)
    order = sorted(scores, key=scores.get)
    k = order[0]
    if len(order) > 1 and scores[order[1]] - scores[k] < 0.05 * scores[k] + 0.05:
        # both explain the depth equally (tiny baseline): the normal, then the tracker decides
        return choose_candidate(cands, order[:2], out.n_depth, R_prior, ambiguity_deg=s.ambiguity_deg)
    return k, "depth-reprojection"


def _refine(out: MotionEstimate, X, okd, m: PairMatches, K, depth_kind, s: MotionSettings) -> None:
    """PnP refinement from the chosen candidate's (out.R, out.t_m) and from a PnP RANSAC start (the
    better is kept), then the joint fit with frame j's depth when there is one. Updates out."""
    starts = [(out.R, out.t_m)]
    alt = pnp_ransac(X[okd], m.xy_j[okd], K, s.refine_threshold_px, s.seed)
    if alt is not None:
        starts.append(alt)
    best = None
    for R0, t0 in starts:
        R, t, inl, rms = refine_pnp(X[okd], m.xy_j[okd], K, R0, t0, threshold_px=s.refine_threshold_px)
        if inl.sum() >= max(6, s.plane_min_matches // 2) and np.isfinite(rms):
            key = (int(inl.sum()), -rms)
            if best is None or key > best[0]:
                best = (key, R, t, inl, rms)
    if best is None:
        return
    _, R, t, inl, rms = best
    out.R, out.t_m, out.n_refine, out.refine_rms_px = R, t, int(inl.sum()), rms
    if m.depth_j is None:
        return
    Xj, okj = backproject(m.xy_j, m.depth_j, K, depth_kind)
    jr = refine_joint(m.xy_i, m.xy_j, X, okd, Xj, okj, K, R, t)
    if jr is not None:
        out.R3, out.t3_m, out.cov, out.n_3d = jr[0], jr[1], jr[2], jr[3]
        out.R, out.t_m = jr[0], jr[1]


def _relabel_candidate(out: MotionEstimate, cands: list[Candidate], t_scaled: dict) -> None:
    """The refined motion uses every match with depth and is ~10x more accurate than any candidate:
    the decomposition's physical candidate is the one it agrees with (rotation first; the twin with
    the same R by the direction of t)."""
    tr = out.t_m / max(np.linalg.norm(out.t_m), 1e-12)

    def dist(kk):
        tk = cands[kk].t_over_d / max(np.linalg.norm(cands[kk].t_over_d), 1e-12)
        return (round(_rot_angle_deg(cands[kk].R, out.R), 6), float(-tk @ tr))

    k2 = min(range(len(cands)), key=dist)
    out.chosen_initial, out.choice_initial = out.chosen, out.choice
    if k2 != out.chosen:
        out.chosen, out.choice = k2, "depth-motion"
        out.R_decomp, out.n = cands[k2].R, cands[k2].n
        out.t_decomp_m = t_scaled.get(k2)
