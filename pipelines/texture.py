"""Texture votes for registration: SIFT keypoints of the amplitude image lifted to 3-D by the depth,
matched between frames, and one robust rigid fit of the pooled 3-D-3-D matches with its covariance.

Point-to-plane ICP on a scene of a few large planes (a desk, a wall, a floor) leaves the directions
along them nearly free: a frame slid along the desk fits the desk. A keypoint is a point, not a plane:
three matches that are not collinear fix all six degrees of freedom, on a plane too. So a segment's
correction (a switching bias is one rigid world transform for every frame after the loss) can be read
from where the segment's keypoints lie against the same keypoints seen by trusted frames.

The features are the stitching stage's (pipelines.stitching): the same feature image of the amplitude,
its SIFT, its mutual ratio-test matching and its lifting of a keypoint with the depth (the 3 x 3
flying-pixel test of decompose.backproject), on images undistorted the way it undistorts them.

Conventions: T_world_camera (4, 4) maps camera points into the world; a correction C (4, 4) maps the
segment's world points onto the trusted frames' (C @ T_world_camera is the corrected pose); its
covariance is that of the twist [rotation vector (rad), translation (m)] about a pivot (3,), the
perturbation C <- exp(dphi) about the pivot, then dt.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from scanmap.config import RegistrationConfig, StitchConfig
from scanmap.errors import ScanmapError, warn
from scanmap.geometry import pose_error, skew

from .segment_partial import from_twist
from .stitching.amplitude import feature_image
from .stitching.decompose import backproject
from .stitching.features import Features, detect_features, match_features
from .stitching.run import _amp_mask, _depth_as_radial, _Undistorter, feature_scale


@dataclass
class Keypoints:
    """A frame's keypoints that have depth: features (the stitching's: xy (k, 2) undistorted pixels,
    desc (k, 128) uint8, size (k,)), points (k, 3) in the camera frame (m), f_px the focal length
    (pixels) their lateral noise scales with."""
    features: Features
    points: np.ndarray
    f_px: float = 1.0

    def __len__(self) -> int:
        return int(self.points.shape[0])


class KeypointLifter:
    """Frame -> Keypoints for one camera, as the stitching stage prepares its views (_prepare)."""

    def __init__(self, camera, cfg: StitchConfig):
        self.und = _Undistorter(camera)
        self.K = np.asarray(camera.K, float)
        self.depth_kind = _depth_as_radial(camera)
        self.cfg = cfg
        self.scale = feature_scale(camera.width, camera.height, cfg)

    def __call__(self, frame) -> Keypoints | None:
        if frame.amplitude is None:
            return None
        cfg, und = self.cfg, self.und
        mask = und(_amp_mask(frame).astype(np.uint8), True) > 0
        amp = und(frame.amplitude.astype(np.float32), False)
        depth = und(np.where(frame.valid, frame.depth_m, 0).astype(np.float32), True)
        img = feature_image(amp, mask, scaling=cfg.feature_scaling, lo_pct=cfg.lo_percentile,
                            hi_pct=cfg.hi_percentile, gamma=cfg.gamma, clahe=cfg.clahe, clahe_clip=cfg.clahe_clip)
        f = detect_features(img, mask, n_features=cfg.n_features, contrast_threshold=cfg.contrast_threshold,
                            scale=self.scale)
        if len(f) == 0:
            return Keypoints(f, np.zeros((0, 3)), float(self.K[0, 0]))
        X, ok = backproject(f.xy, depth, self.K, self.depth_kind)
        return Keypoints(Features(f.xy[ok], f.desc[ok], f.size[ok]), X[ok], float(self.K[0, 0]))


class LazyKeypoints:
    """Frame position -> Keypoints (None: no amplitude, or the frame does not load), made on the first
    ask from the session's frame and kept: registration asks only for the frames of a segment it is
    about to leave out and their trusted partners, so SIFT runs on a few frames, not all (SIFT on every
    frame in the clouds stage cost 15 % of a reconstruction, session 12)."""

    def __init__(self, session, cfg: StitchConfig):
        self.session = session
        self.lift = KeypointLifter(session.camera, cfg)
        self.made: dict[int, Keypoints | None] = {}

    def __call__(self, i: int) -> Keypoints | None:
        if i not in self.made:
            try:
                self.made[i] = self.lift(self.session.load_frame(self.session.frames[i]))
            except ScanmapError as exc:
                warn(f"{self.session.name}: no keypoints for frame {i} ({exc})")
                self.made[i] = None
        return self.made[i]


def point_covariances(points_cam: np.ndarray, R_world_camera: np.ndarray, sigma_px: float, f_px: float,
                      sigma_range_m: float, sigma_range_rel: float) -> np.ndarray:
    """(n, 3, 3) world-frame covariances of keypoints lifted by the depth, points_cam (n, 3): lateral
    noise of the keypoint's pixel (sigma_px at the range, f_px the focal length) across the ray, the
    range noise (growing with the range) along it: the depth, not the image, is what is uncertain."""
    r = np.maximum(np.linalg.norm(points_cam, axis=1), 1e-6)
    u = points_cam / r[:, None]
    lat2 = (sigma_px * r / f_px) ** 2
    rng2 = (sigma_range_m + sigma_range_rel * r) ** 2
    C = lat2[:, None, None] * np.eye(3) + (rng2 - lat2)[:, None, None] * (u[:, :, None] * u[:, None, :])
    return R_world_camera @ C @ R_world_camera.T


def kabsch(P: np.ndarray, Q: np.ndarray, w: np.ndarray | None = None) -> np.ndarray:
    """Rigid transforms (b, 4, 4) minimising sum w |R p + t - q|^2 for batches P, Q (b, n, 3), weights
    (b, n) (default equal); a reflection is turned into the nearest rotation."""
    w = np.ones(P.shape[:2]) if w is None else w
    ws = w / np.maximum(w.sum(axis=1, keepdims=True), 1e-300)
    cp, cq = np.einsum("bn,bnk->bk", ws, P), np.einsum("bn,bnk->bk", ws, Q)
    Hm = np.einsum("bn,bni,bnj->bij", ws, P - cp[:, None], Q - cq[:, None])
    U, _, Vt = np.linalg.svd(Hm)
    d = np.sign(np.linalg.det(np.transpose(Vt, (0, 2, 1)) @ np.transpose(U, (0, 2, 1))))
    D = np.tile(np.eye(3), (len(P), 1, 1))
    D[:, 2, 2] = np.where(d == 0, 1.0, d)
    R = np.transpose(Vt, (0, 2, 1)) @ D @ np.transpose(U, (0, 2, 1))
    T = np.tile(np.eye(4), (len(P), 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = cq - np.einsum("bij,bj->bi", R, cp)
    return T


def _residuals(C: np.ndarray, P: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """(b, n) distances |C p - q| of hypotheses C (b, 4, 4) for points P, Q (n, 3)."""
    return np.linalg.norm(np.einsum("bij,nj->bni", C[:, :3, :3], P) + C[:, None, :3, 3] - Q, axis=2)


def ransac_rigid(P: np.ndarray, Q: np.ndarray, gate: np.ndarray, iters: int = 400,
                 rng: np.random.Generator | None = None) -> np.ndarray:
    """Inliers (n,) bool of the rigid transform, from 3 random matches, that explains the most matches
    P -> Q (n, 3) within gate (n,) metres. Descriptor matches on repeated texture (keyboard keys, a
    monitor's edge) are often wrong: a least-squares fit over them all would be theirs."""
    n = len(P)
    if n < 3:
        return np.zeros(n, bool)
    rng = np.random.default_rng(0) if rng is None else rng
    pick = np.array([rng.choice(n, 3, replace=False) for _ in range(iters)])
    # a triplet of nearly collinear points leaves the turn about their line free: skipped
    a, b, c = P[pick[:, 0]], P[pick[:, 1]], P[pick[:, 2]]
    area = np.linalg.norm(np.cross(b - a, c - a), axis=1)
    pick = pick[area > 1e-4]
    if len(pick) == 0:
        return np.zeros(n, bool)
    hyp = kabsch(P[pick], Q[pick])
    ok = _residuals(hyp, P, Q) <= gate
    return ok[int(np.argmax(ok.sum(axis=1)))]


@dataclass
class RigidFit:
    """A weighted least-squares rigid fit of 3-D matches: C (4, 4), cov (6, 6) of its twist about
    pivot, the inliers' rms distance before (at C = identity) and after (m), their count."""
    C: np.ndarray
    cov: np.ndarray
    pivot: np.ndarray
    rms_before: float
    rms_after: float
    n: int
    chi2_dof: float = np.nan


def weighted_rigid(P: np.ndarray, Q: np.ndarray, cov_P: np.ndarray, cov_Q: np.ndarray, pivot: np.ndarray,
                   C0: np.ndarray | None = None, iters: int = 8) -> RigidFit:
    """Gauss-Newton of C minimising sum e^T W e, e = C p - q, W = (R cov_p R^T + cov_q)^-1, for matches
    P, Q (n, 3) with covariances (n, 3, 3); the covariance of the twist about pivot (3,) is the inverse
    of the normal matrix scaled by the reduced chi-square when that is above 1 (the noise model is a
    guess: real depth errs more than it says)."""
    C = kabsch(P[None], Q[None])[0] if C0 is None else C0.copy()
    for _ in range(iters):
        R = C[:3, :3]
        Pw = P @ R.T + C[:3, 3]
        e = Pw - Q
        W = np.linalg.inv(R @ cov_P @ R.T + cov_Q)
        J = np.concatenate([-skew(Pw - pivot), np.tile(np.eye(3), (len(P), 1, 1))], axis=2)   # (n, 3, 6)
        A = np.einsum("nki,nkl,nlj->ij", J, W, J)
        g = np.einsum("nki,nkl,nl->i", J, W, e)
        step = -np.linalg.solve(A, g)
        C = from_twist(step, pivot) @ C
        if np.linalg.norm(step) < 1e-9:
            break
    R = C[:3, :3]
    e = P @ R.T + C[:3, 3] - Q
    W = np.linalg.inv(R @ cov_P @ R.T + cov_Q)
    chi2 = float(np.einsum("nk,nkl,nl->", e, W, e)) / max(3 * len(P) - 6, 1)
    cov = np.linalg.inv(A) * max(chi2, 1.0)
    return RigidFit(C, cov, pivot, float(np.sqrt(np.mean(np.sum((P - Q) ** 2, axis=1)))),
                    float(np.sqrt(np.mean(np.sum(e ** 2, axis=1)))), len(P), chi2)


@dataclass
class TextureVote:
    """What a segment's pooled keypoint matches say: fit None when they say nothing (too few matches
    or inliers), else the rigid fit and the frames that gave its inliers."""
    fit: RigidFit | None = None
    matches: int = 0
    inliers: int = 0
    frames: int = 0                  # segment frames with inliers
    partners: int = 0                # trusted frames with inliers
    sigma_m: np.ndarray = field(default_factory=lambda: np.full(6, np.inf))   # per direction, weakest first
    split_m: float = np.inf          # the halves' fits apart at the segment's first frame (segment_vote)
    split_deg: float = np.inf
    reason: str = ""

    def summary(self) -> dict:
        d = {"matches": self.matches, "inliers": self.inliers, "frames": self.frames, "partners": self.partners,
             "reason": self.reason}
        if self.fit is not None:
            dd, a = pose_error(np.eye(4), self.fit.C)
            d.update(correction_mm=float(1000 * dd), correction_deg=float(np.degrees(a)),
                     sigma_mm=float(1000 * self.sigma_m[0]), rms_before_mm=1000 * self.fit.rms_before,
                     rms_after_mm=1000 * self.fit.rms_after, chi2_dof=self.fit.chi2_dof,
                     split_mm=1000 * self.split_m, split_deg=self.split_deg)
        return {k: (None if isinstance(x, float) and not np.isfinite(x) else x) for k, x in d.items()}


def pooled_matches(keypoints: list, T: np.ndarray, pairs: list[tuple[int, int]], cfg: RegistrationConfig) -> tuple:
    """The 3-D matches of frame pairs (j, i) (j of the segment, i trusted) at the poses T (m, 4, 4),
    each pair's own outliers (no rigid motion of the pair within texture_inlier_m explains them) left
    out, pooled: world points of the j sides P (n, 3) and the i sides Q (n, 3), their covariances
    (n, 3, 3) each, and the pair (n, 2) each match came from."""
    P, Q, cP, cQ, src = [], [], [], [], []
    for j, i in pairs:
        a, b = keypoints[j], keypoints[i]
        if a is None or b is None or len(a) < 3 or len(b) < 3:
            continue
        mm = match_features(a.features, b.features)
        if len(mm) < 8:
            continue
        pa, pb = a.points[mm[:, 0]], b.points[mm[:, 1]]
        wa, wb = pa @ T[j, :3, :3].T + T[j, :3, 3], pb @ T[i, :3, :3].T + T[i, :3, 3]
        ok = ransac_rigid(wa, wb, np.full(len(wa), cfg.texture_inlier_m))
        if ok.sum() < 8:
            continue
        P.append(wa[ok])
        Q.append(wb[ok])
        noise = (cfg.texture_sigma_px, cfg.texture_sigma_range_m, cfg.texture_sigma_range_rel)
        cP.append(point_covariances(pa[ok], T[j, :3, :3], noise[0], a.f_px, *noise[1:]))
        cQ.append(point_covariances(pb[ok], T[i, :3, :3], noise[0], b.f_px, *noise[1:]))
        src.append(np.tile([j, i], (int(ok.sum()), 1)))
    if not P:
        z = np.zeros((0, 3))
        return z, z, np.zeros((0, 3, 3)), np.zeros((0, 3, 3)), np.zeros((0, 2), int)
    return np.vstack(P), np.vstack(Q), np.concatenate(cP), np.concatenate(cQ), np.vstack(src)


def segment_vote(keypoints: list, T: np.ndarray, pairs: list[tuple[int, int]], pivot: np.ndarray,
                 length: float, cfg: RegistrationConfig) -> TextureVote:
    """One rigid correction for all the segment frames of `pairs` (j, i) together (a switching bias is
    one rigid change of the whole segment): RANSAC over the pooled matches, then the weighted fit of
    its inliers about pivot (3,). sigma_m: the fit's standard deviation per eigen-direction of its
    covariance, rotation scaled by `length` (m, the scene's distance: a turn of 1/length rad moves
    points as far as 1 m), weakest first. split_m / split_deg: how far apart the fits of the two halves
    of the segment frames (alternating) put the segment's first frame: the covariance counts noise
    only, a systematic error of the lifted keypoints (depth and image not of one instant, a misregistered
    depth) differs from frame to frame and shows there."""
    P, Q, cP, cQ, src = pooled_matches(keypoints, T, pairs, cfg)
    v = TextureVote(matches=len(P))
    inl = ransac_rigid(P, Q, np.full(len(P), cfg.texture_inlier_m))
    v.inliers = int(inl.sum())
    v.frames, v.partners = len(set(src[inl, 0].tolist())), len(set(src[inl, 1].tolist()))
    if v.inliers < cfg.texture_min_inliers:
        v.reason = f"{v.inliers} of {len(P)} keypoint matches agree on one rigid motion (need {cfg.texture_min_inliers})"
        return v
    v.fit = weighted_rigid(P[inl], Q[inl], cP[inl], cQ[inl], pivot)
    S = np.diag([length] * 3 + [1.0] * 3)
    v.sigma_m = np.sqrt(np.maximum(np.linalg.eigvalsh(S @ v.fit.cov @ S), 0.0))[::-1]
    frames = sorted(set(src[inl, 0].tolist()))
    half = np.isin(src[:, 0], frames[::2])
    fits = [weighted_rigid(P[m], Q[m], cP[m], cQ[m], pivot, v.fit.C)
            for m in (inl & half, inl & ~half) if m.sum() >= max(cfg.texture_min_inliers // 2, 3)]
    if len(fits) == 2:
        T0 = T[pairs[0][0]]
        d, a = pose_error(fits[0].C @ T0, fits[1].C @ T0)
        v.split_m, v.split_deg = float(d), float(np.degrees(a))
    return v


def decisive(v: TextureVote, cfg: RegistrationConfig, min_frames: int) -> bool:
    """Does the vote fix every direction (sigma_m at most texture_max_sigma_m), from at least min_frames
    segment frames and as many trusted ones, its two halves agreeing within vote_agree_m and
    vote_agree_deg?"""
    if v.fit is None:
        return False
    return bool(v.sigma_m[0] <= cfg.texture_max_sigma_m and v.frames >= min_frames and v.partners >= min_frames
                and v.split_m <= cfg.vote_agree_m and v.split_deg <= cfg.vote_agree_deg)
