"""Camera on the tracker (T_tracker_camera) from a recording of a static scene.

For frames i, j the camera's motion A = T_ci_cj comes from depth registration (point-to-plane ICP) and
the tracker's motion B = T_ti_tj from the pose stream; both describe one rigid body, so B X = X A with
X = T_tracker_camera. Rotation from the rotation axes (Kabsch on log maps), translation by linear least
squares, then a robust joint refinement, each pair weighted by its ICP's information matrix (range noise
makes some pairs' ICP far less certain, and along some directions only) with a chi-square test against
ICP slips; bootstrap over the motion pairs gives the uncertainty. The ICP
is kept here on purpose (self-contained, initialised from the tracker): calibration must not depend on
the reconstruction's registration stage it is meant to improve.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from pipelines.clouds import flying_pixel_mask
from scanmap import geometry as g
from scanmap.camera import depth_to_points
from scanmap.config import CloudConfig
from scanmap.errors import ScanmapError, warn


@dataclass
class CameraTrackerResult:
    T_tracker_camera: np.ndarray
    T_tracker_camera_stored: np.ndarray
    pairs_used: int
    pairs_tried: int
    sigma_translation_mm: float
    sigma_rotation_deg: float
    sigma_axes: list
    residual_mm: np.ndarray          # per pair, refined X
    residual_deg: np.ndarray
    improvement: dict = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        d, a = g.pose_error(self.T_tracker_camera_stored, self.T_tracker_camera)
        return {"T_tracker_camera": self.T_tracker_camera.tolist(),
                "T_tracker_camera_stored": self.T_tracker_camera_stored.tolist(),
                "change_from_stored_mm": 1e3 * float(d), "change_from_stored_deg": math.degrees(float(a)),
                "uncertainty": {"translation_mm": self.sigma_translation_mm, "rotation_deg": self.sigma_rotation_deg,
                                "translation_axes": self.sigma_axes,
                                "method": "bootstrap over motion pairs, 1 sigma"},
                "pairs_used": self.pairs_used, "pairs_tried": self.pairs_tried,
                "residual_mm": float(np.median(self.residual_mm)) if len(self.residual_mm) else None,
                "residual_deg": float(np.median(self.residual_deg)) if len(self.residual_deg) else None,
                "improvement": self.improvement, "notes": self.notes}


def _cloud(p, voxel):
    import open3d as o3d
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
    pc = pc.voxel_down_sample(voxel)
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * voxel, max_nn=30))
    pc.orient_normals_towards_camera_location(np.zeros(3))
    return pc


def icp_pair(src, dst, T_init, max_corr, iterations=40, robust=False):
    """Point-to-plane ICP of src onto dst from T_init; src/dst are (coarse, fine) open3d cloud pairs.
    Coarse-to-fine: wide gates on the coarse clouds absorb the hand-measured X, a tight gate on the fine
    clouds gives the accuracy. Returns (T_dst_src, fitness, rmse) of the last stage."""
    import open3d as o3d
    reg = o3d.pipelines.registration
    T = np.asarray(T_init, float)
    stages = ((0, max_corr), (0, max_corr / 2), (1, max_corr / 4))
    for level, gate in stages:
        # robust: a Tukey kernel against flying pixels and overlap edges (measured: not better on average)
        est = (reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=gate / 2)) if robust
               else reg.TransformationEstimationPointToPlane())
        r = reg.registration_icp(src[level], dst[level], gate, T, est,
                                 reg.ICPConvergenceCriteria(relative_fitness=1e-7, relative_rmse=1e-7,
                                                            max_iteration=iterations))
        T = np.asarray(r.transformation)
    return T, float(r.fitness), float(r.inlier_rmse)


def solve_ax_xb(A: np.ndarray, B: np.ndarray, weights=None):
    """Closed form X for B_k X = X A_k (A, B (m,4,4)): rotation by Kabsch on the rotation vectors
    (beta = R_X alpha), translation from (R_B - I) t_X = R_X t_A - t_B."""
    alpha = Rotation.from_matrix(A[:, :3, :3]).as_rotvec()
    beta = Rotation.from_matrix(B[:, :3, :3]).as_rotvec()
    w = np.ones(len(A)) if weights is None else np.asarray(weights, float)
    H = (alpha * w[:, None]).T @ beta
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1, 1, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    M = (B[:, :3, :3] - np.eye(3)) * np.sqrt(w)[:, None, None]
    rhs = (np.einsum("ij,mj->mi", R, A[:, :3, 3]) - B[:, :3, 3]) * np.sqrt(w)[:, None]
    t, *_ = np.linalg.lstsq(M.reshape(-1, 3), rhs.reshape(-1), rcond=None)
    return g.make_T(R, t)


def pair_residuals(X, A, B):
    """(dist_m (m,), angle_rad (m,)) of X A_k against B_k X (the camera's motion seen both ways)."""
    return g.pose_error(B @ X[None], X[None] @ A)


def camera_residuals(X, A, B):
    """(m, 6) [rotation vector, translation] of D_k = A_k (X^-1 B_k X)^-1: the ICP motion's error against
    the tracker's, as a left perturbation in camera i's frame, which is the frame and the order of
    Open3D's ICP information matrix (p -> p + w x p + t)."""
    P = g.invert(X)[None] @ B @ X[None]
    D = A @ np.linalg.inv(P)
    return np.hstack([Rotation.from_matrix(D[:, :3, :3]).as_rotvec(), D[:, :3, 3]])


def pair_whiteners(info, sigma_m=2e-3, sigma_rad=math.radians(0.1), power=1.0, floor_m=0.0, floor_rad=0.0):
    """(m, 6, 6) W_k with |W_k r|^2 = r^T C_k^-1 r for the ICP information matrices info (m, 6, 6, Open3D's
    [rotation, translation] order). C_k = info_k^-1 scaled so the median pair has sigma_m of translation
    (a typical pair keeps the unweighted sigma), in units of (sigma_rad, sigma_m) raised to the matrix power
    `power` (1: the information as is; 0: every pair alike), plus a floor (floor_rad, floor_m) for what
    the ICP's information does not see (tracker noise, range bias)."""
    C = np.linalg.inv(np.asarray(info, float) + 1e-9 * np.eye(6))
    sc = sigma_m / np.median(np.sqrt(np.trace(C[:, 3:, 3:], axis1=1, axis2=2) / 3))
    S = np.diag([sigma_rad] * 3 + [sigma_m] * 3)
    Si = np.linalg.inv(S)
    F = np.diag([floor_rad ** 2] * 3 + [floor_m ** 2] * 3)
    W = []
    for c in C:
        w, V = np.linalg.eigh(Si @ (sc ** 2 * c) @ Si)
        ck = S @ (V @ np.diag(np.maximum(w, 1e-12) ** power) @ V.T) @ S + F
        W.append(np.linalg.cholesky(np.linalg.inv(ck)).T)
    return np.array(W)


def refine_ax_xb(X0, A, B, sigma_m=2e-3, sigma_rad=math.radians(0.1), f_scale=2.0, X_prior=None,
                 prior_m=0.02, prior_rad=math.radians(3.0), W=None):
    """Robust least squares of B X = X A over X, starting at X0. X_prior (the stored, hand-measured X)
    adds a weak prior of prior_m / prior_rad per axis: it decides only the directions the motion leaves
    unobserved (the translation along the axis of a motion that turns about one axis only).
    W (m, 6, 6, from pair_whiteners): whiten each pair's camera_residuals with it instead of dividing the
    tracker-frame residual by sigma_m / sigma_rad."""
    def unpack(x):
        X = X0.copy()
        X[:3, :3] = Rotation.from_rotvec(x[:3]).as_matrix() @ X0[:3, :3]
        X[:3, 3] = X0[:3, 3] + x[3:]
        return X

    def fun(x):
        X = unpack(x)
        if W is not None:
            r = np.einsum("mij,mj->mi", W, camera_residuals(X, A, B)).ravel()
        else:
            L = B @ X[None]
            Rr = X[None] @ A
            rt = (L[:, :3, 3] - Rr[:, :3, 3]) / sigma_m
            rr = Rotation.from_matrix(np.swapaxes(L[:, :3, :3], 1, 2) @ Rr[:, :3, :3]).as_rotvec() / sigma_rad
            r = np.hstack([rt, rr]).ravel()
        if X_prior is not None:
            dp = (X[:3, 3] - X_prior[:3, 3]) / prior_m
            dr = Rotation.from_matrix(X_prior[:3, :3].T @ X[:3, :3]).as_rotvec() / prior_rad
            r = np.r_[r, dp, dr]
        return r

    # Cauchy: an ICP slip (a wide turn over little overlap) costs its pair almost all influence
    s = least_squares(fun, np.zeros(6), loss="cauchy", f_scale=f_scale, x_scale="jac")
    return unpack(s.x)


def flying_pixel_test(clouds: CloudConfig | None = None) -> tuple[float, float, int]:
    """(rel, abs_m, min_neighbours) of pipelines.clouds.flying_pixel_mask from the [clouds] section: a
    flying pixel is the same thing for the calibration as for the reconstruction."""
    c = clouds or CloudConfig()
    return c.flying_rel, c.flying_abs, c.flying_min_neighbours


def _frame_clouds(session, indices, voxel, coarse_factor=1.0, flying=None):
    """{index: (coarse, fine) open3d clouds} and the indices used. flying: (rel, abs_m, min_neighbours)
    of pipelines.clouds.flying_pixel_mask, or None to keep every valid pixel."""
    clouds, used = {}, []
    for fr in session.iter_frames(indices):
        valid = fr.valid
        if flying is not None:
            # mixed pixels at depth edges lie on rays of their own frame: left in, they pull every pair's
            # ICP the same way (measured: 2.2 mm of X bias on a noise-free render, see tests)
            valid = flying_pixel_mask(fr.depth_m, valid, *flying)
        p, _ = depth_to_points(fr.depth_m, session.camera, valid)
        if len(p) < 500:
            warn(f"frame {fr.index}: only {len(p)} valid points; skipped")
            continue
        fine = _cloud(p, voxel)
        clouds[fr.index] = (fine if coarse_factor == 1 else _cloud(p, coarse_factor * voxel), fine)
        used.append(fr.index)
    return clouds, used


def map_consistency(clouds, T_world_camera: dict, pairs, gate=0.05, max_points=3000, rng=None):
    """Median point-to-plane distance (m) of each frame's points to its pair partner's surface in the
    world frame, over pairs: how well frames agree when placed with the tracker and a given X, which is
    how the reconstruction places them."""
    rng = rng or np.random.default_rng(0)
    med = []
    for i, j in pairs:
        ci = clouds[i][1]
        R_i = T_world_camera[i][:3, :3]
        pi = g.transform_points(T_world_camera[i], np.asarray(ci.points))
        ni = np.asarray(ci.normals) @ R_i.T
        pj = np.asarray(clouds[j][1].points)
        if len(pj) > max_points:
            pj = pj[rng.choice(len(pj), max_points, replace=False)]
        pj = g.transform_points(T_world_camera[j], pj)
        d, k = cKDTree(pi).query(pj, distance_upper_bound=gate)
        ok = np.isfinite(d)
        if ok.sum() > 50:
            med.append(np.median(np.abs(np.einsum("ni,ni->n", pj[ok] - pi[k[ok]], ni[k[ok]]))))
    return float(np.median(med)) if med else float("nan")


def _turning_pairs(used: list[int], T_tr: dict, cfg) -> list[tuple[float, int, int]]:
    """(angle_deg, i, j): every frame with the next ``pair_gap``, kept if the tracker turned enough
    between them to carry information (and not so much that the views hardly overlap); widest first."""
    cand = []
    for a, i in enumerate(used):
        for j in used[a + 1:a + 1 + cfg.pair_gap]:
            B = g.invert(T_tr[i]) @ T_tr[j]
            ang = math.degrees(float(g.rotation_angle(B[:3, :3])))
            if cfg.min_rotation_deg <= ang <= cfg.max_rotation_deg:
                cand.append((ang, i, j))
    if len(cand) < 3:
        raise ScanmapError(f"camera-tracker: only {len(cand)} frame pairs turn by {cfg.min_rotation_deg}-"
                           f"{cfg.max_rotation_deg} deg; "
                           "turn the camera about different axes while recording")
    cand.sort(reverse=True)
    return cand[:cfg.max_pairs]


def _pair_motions(cand, clouds, T_tr: dict, X_stored: np.ndarray, cfg, progress=None):
    """ICP camera motions A (m, 4, 4) and tracker motions B (m, 4, 4) of the pairs whose ICP converged,
    the pairs (i, j), and the ICP information matrices (m, 6, 6) when ``info_weighting``."""
    import open3d as o3d

    As, Bs, pairs, infos = [], [], [], []
    for n, (_, i, j) in enumerate(cand):
        B = g.invert(T_tr[i]) @ T_tr[j]
        A0 = g.invert(X_stored) @ B @ X_stored
        A, fit, rmse = icp_pair(clouds[j], clouds[i], A0, cfg.max_correspondence, robust=cfg.robust_kernel)
        if progress:
            progress(n + 1, len(cand))
        if fit < cfg.min_fitness:
            continue
        As.append(A)
        Bs.append(B)
        pairs.append((i, j))
        if cfg.info_weighting:
            # the fine stage's gate (icp_pair: max_corr / 4)
            infos.append(np.asarray(o3d.pipelines.registration.get_information_matrix_from_point_clouds(
                clouds[j][1], clouds[i][1], cfg.max_correspondence / 4, A)))
    if len(As) < 3:
        raise ScanmapError(f"camera-tracker: ICP converged on only {len(As)} pairs (fitness >= {cfg.min_fitness}); "
                           "is the scene static and in view?")
    return np.array(As), np.array(Bs), pairs, infos


def _inliers(X, A, B, W, cfg):
    """Pairs to keep (a tracker jump or an ICP slip is far off) and W rescaled by the residuals' own scale."""
    if W is not None:
        # chi-square test of the whitened residual, its scale taken from the data (median against chi2(6)'s)
        q = (np.einsum("mij,mj->mi", W, camera_residuals(X, A, B)) ** 2).sum(1)
        k2 = max(float(np.median(q)) / float(chi2.median(6)), 1e-12)
        return q / k2 < chi2.isf(cfg.chi2_reject_p, 6), W / math.sqrt(k2)
    d, a = pair_residuals(X, A, B)
    z = np.hypot(d / max(np.median(d), 1e-4), a / max(np.median(a), 1e-5))
    return z < cfg.outlier_factor, W


def _bootstrap(X, A, B, W, X_stored, cfg, degenerate: bool, notes: list[str]):
    """(sigma_translation_mm, sigma_rotation_deg, per-axis sigmas) from refits on resampled pairs;
    along a direction the motion did not determine, X keeps the stored translation (X is updated)."""
    rng = np.random.default_rng(0)
    boots = []
    for _ in range(cfg.bootstrap):
        k = rng.integers(0, len(A), len(A))
        boots.append(refine_ax_xb(X, A[k], B[k], X_prior=X_stored, W=None if W is None else W[k]))
    if len(boots) < 3:
        return float("nan"), float("nan"), []
    sigma_axes = []
    Xb = np.array(boots)
    dt = Xb[:, :3, 3] - X[:3, 3]
    C = dt.T @ dt / len(Xb)
    w, V = np.linalg.eigh(C)
    for sd, u in zip(np.sqrt(np.maximum(w, 0)), V.T):
        sigma_axes.append({"direction_tracker": u.tolist(), "sigma_mm": 1e3 * float(sd)})
        if 1e3 * sd > cfg.max_sigma_mm and not degenerate:
            X[:3, 3] -= u * (u @ (X[:3, 3] - X_stored[:3, 3]))
            notes.append(f"translation along {np.round(u, 2).tolist()} (tracker frame) is uncertain to "
                         f"{1e3 * sd:.1f} mm: kept the stored value there")
    sig_t = 1e3 * float(np.sqrt(np.trace(C)))
    sig_r = math.degrees(float(np.sqrt(np.mean(g.pose_error(Xb, np.broadcast_to(X, Xb.shape))[1] ** 2))))
    return sig_t, sig_r, sigma_axes


def calibrate_camera_tracker(session, cfg, progress=None, cloud_cfg=None) -> CameraTrackerResult:
    """X = T_tracker_camera from a session of a static scene (cfg: CameraTrackerConfig; cloud_cfg: the
    CloudConfig whose flying-pixel test is used, the reconstruction's by default)."""
    X_stored = np.asarray(session.T_tracker_camera, float)
    recs = session.frames[::max(1, cfg.frame_step)]
    t_f = np.array([r.t for r in recs])
    T_trk, ok = session.poses.at(t_f)
    idx = [r.index for r, v in zip(recs, ok) if v]
    if len(idx) < 4:
        raise ScanmapError(f"camera-tracker: only {len(idx)} frames have a valid tracker pose")
    T_tr = {r.index: T for r, T, v in zip(recs, T_trk, ok) if v}
    flying = flying_pixel_test(cloud_cfg) if cfg.flying_pixel_filter else None
    clouds, used = _frame_clouds(session, idx, cfg.voxel, flying=flying)
    cand = _turning_pairs(used, T_tr, cfg)
    A, B, pairs, infos = _pair_motions(cand, clouds, T_tr, X_stored, cfg, progress)
    W = None
    if cfg.info_weighting:
        W = pair_whiteners(np.array(infos), power=cfg.info_power, floor_m=1e-3 * cfg.info_floor_mm,
                           floor_rad=math.radians(cfg.info_floor_deg))
    X = refine_ax_xb(solve_ax_xb(A, B), A, B, X_prior=X_stored, W=W)
    d, a = pair_residuals(X, A, B)
    # drop pairs far off (a tracker jump, an ICP slip), then solve again
    keep, W = _inliers(X, A, B, W, cfg)
    notes = []
    if (~keep).any() and keep.sum() >= 3:
        notes.append(f"{int((~keep).sum())} motion pairs dropped as outliers")
        A, B = A[keep], B[keep]
        W = None if W is None else W[keep]
        pairs = [p for p, k in zip(pairs, keep) if k]
        X = refine_ax_xb(solve_ax_xb(A, B), A, B, X_prior=X_stored, W=W)
        d, a = pair_residuals(X, A, B)
    axes = Rotation.from_matrix(B[:, :3, :3]).as_rotvec()
    sv = np.linalg.svd(axes / np.linalg.norm(axes, axis=1, keepdims=True), compute_uv=False)
    degenerate = sv[-1] / sv[0] < cfg.min_axis_spread
    if degenerate:
        # measured on `scanmap simulate` walks: the translation then comes out biased by several mm (up to
        # 13 mm) while the bootstrap claims ~3 mm, so only the rotation is taken from such a recording
        X[:3, 3] = X_stored[:3, 3]
        notes.append(f"rotations were mostly about one axis (axis spread {sv[-1] / sv[0]:.2f} < "
                     f"{cfg.min_axis_spread}): rotation updated, translation kept at the stored value; "
                     "record again turning about all three axes to calibrate the translation")
    sig_t, sig_r, sigma_axes = _bootstrap(X, A, B, W, X_stored, cfg, degenerate, notes)
    if sigma_axes:
        d, a = pair_residuals(X, A, B)
    # improvement to the reconstruction: do frames placed by the tracker agree better with the new X?
    T_w_stored = {i: T_tr[i] @ X_stored for i in used}
    T_w_new = {i: T_tr[i] @ X for i in used}
    cons_pairs = [(i, j) for i, j in zip(used[:-1], used[1:])] + pairs
    imp = {"metric": "median point-to-plane distance between paired frames placed by the tracker poses and X, mm",
           "stored_mm": 1e3 * map_consistency(clouds, T_w_stored, cons_pairs),
           "estimated_mm": 1e3 * map_consistency(clouds, T_w_new, cons_pairs)}
    return CameraTrackerResult(X, X_stored, len(A), len(cand), sig_t, sig_r, sigma_axes, 1e3 * d, np.degrees(a), imp, notes)
