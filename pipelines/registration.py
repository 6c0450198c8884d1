"""Registration: the depth decides which tracker poses stand, which are repaired and which are left out.

A healthy Lighthouse pose (sub-millimetre jitter) beats point-to-plane ICP on ToF depth (millimetres of
noise), so frames the tracker has right keep their tracker pose. The stream's fault hints
(pipelines.poses: holds, jumps, losses, steps) only say where to look. Every frame is checked against
the geometry of trusted frames:

1. screening: every trusted frame's cloud at its tracker pose is compared with its nearest trusted
   frames (truncated point-to-plane residuals, leave-one-out); a frame clearly less consistent than the
   others loses its trust and is checked like a hinted one (samples marked valid that are wrong);
2. segments (a possible switching bias after a loss or an unreturned step): the first frames of the
   segment are registered (ICP, Open3D point-to-plane, coarse to fine) to the trusted frames; a bias is
   confirmed only if several frames agree on it (their corrections within a few millimetres of the
   medoid vote's), each correction clearly improves their consistency and the agreeing corrections
   together constrain every direction (their point-to-plane information matrices summed, judged like a
   single frame's: absolutely or as well as the scene's trusted frames are held); if the tracker poses
   are consistent already there is no bias, else the segment's frames are checked one by one;
3. suspects (hinted, screened out, or in an unconfirmed segment): ICP from the prior, from the pose
   bridged between trusted frames and (for a hold) the bridged position with the tracker's orientation;
   the best is applied only when it is well constrained in every direction (smallest eigenvalue of the
   scaled information matrix) and clearly improves the consistency with several trusted frames. A
   tracker pose that is already consistent stands; anything else is left out and reported with the
   reason, never fused at a guessed pose;
4. optionally (check_frames / refine_healthy) the leave-one-out ICP check of healthy frames.
"""
from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from scanmap import geometry
from scanmap.config import RegistrationConfig
from scanmap.errors import ScanmapError, warn

from .fusion import VoxelFusion
from .map_anchor import first_segment_anchor, weak_anchor
from .pose_bridge import bridge_pose
from .segment_partial import constrained_correction, from_twist as _from_twist, twist as _twist
from .stretch_drift import check_weight, fit_drift, move_sizes, moves, spread, stretches
from .texture import decisive, segment_vote


@dataclass
class FrameCloud:
    """A frame's cloud downsampled for registration: points (n, 3), normals (n, 3) in the camera frame."""

    points: np.ndarray
    normals: np.ndarray


@dataclass
class RegistrationResult:
    T_world_camera: np.ndarray               # (m, 4, 4) final poses
    used: np.ndarray                          # (m,) bool: frames to fuse and export
    status: list[str]                         # per frame: tracker | verified | segment | repaired | bridged | rejected
    correction_m: np.ndarray                  # (m,) |final - prior| translation
    correction_deg: np.ndarray                # (m,)
    fitness: np.ndarray                       # (m,) ICP fitness where ICP ran, nan elsewhere
    segments: list[dict] = field(default_factory=list)
    checks: list[dict] = field(default_factory=list)   # leave-one-out ICP of healthy frames
    decisions: list[dict] = field(default_factory=list)  # every frame not kept as tracker: what and why
    drift: list[dict] = field(default_factory=list)      # stretches of trusted frames checked for a slow drift


def _o3d_cloud(points, normals):
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    pc.normals = o3d.utility.Vector3dVector(np.asarray(normals, dtype=np.float64))
    return pc


def _kernel(cfg: RegistrationConfig, scale: float):
    import open3d as o3d

    reg = o3d.pipelines.registration
    if cfg.kernel == "tukey":
        return reg.TukeyLoss(k=scale)
    if cfg.kernel == "huber":
        return reg.HuberLoss(k=scale)
    if cfg.kernel == "cauchy":
        return reg.CauchyLoss(k=scale)
    return None


def _crop(target, source, T: np.ndarray, margin: float):
    """The part of `target` near the source's bounding box under T (Open3D rebuilds the target's
    k-d tree on every call: a small target is most of the speed)."""
    p = np.asarray(source.points) @ T[:3, :3].T + T[:3, 3]
    lo, hi = p.min(axis=0) - margin, p.max(axis=0) + margin
    q = np.asarray(target.points)
    idx = np.flatnonzero(np.all((q >= lo) & (q <= hi), axis=1))
    if len(idx) == len(q):
        return target
    return target.select_by_index(idx)


def icp(source, target_levels, init: np.ndarray, cfg: RegistrationConfig, levels: slice = slice(None)):
    """Coarse-to-fine point-to-plane ICP of an Open3D cloud `source` (with normals) to pre-downsampled
    targets (one per cfg.voxels level; `levels` selects which run). `source` is one cloud, downsampled
    here per level, or its levels already downsampled (a list, _source_levels). Returns (T (4,4),
    fitness, inlier_rmse) of the last level run."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    T = np.asarray(init, dtype=np.float64).copy()
    fitness, rmse = 0.0, np.inf
    sources = source if isinstance(source, list) else [None] * len(cfg.voxels)
    for voxel, iters, target, src in list(zip(cfg.voxels, cfg.max_iterations, target_levels, sources))[levels]:
        if src is None:
            src = source.voxel_down_sample(voxel)
        target = _crop(target, src, T, 2 * cfg.distance_factor * voxel + 0.05)
        if len(src.points) < 20 or len(target.points) < 20:
            return T, 0.0, np.inf
        k = _kernel(cfg, cfg.kernel_scale_factor * voxel)
        est = reg.TransformationEstimationPointToPlane(k) if k is not None else reg.TransformationEstimationPointToPlane()
        res = reg.registration_icp(src, target, cfg.distance_factor * voxel, T, est,
                                   reg.ICPConvergenceCriteria(max_iteration=iters, relative_fitness=1e-7,
                                                              relative_rmse=1e-7))
        T, fitness, rmse = np.asarray(res.transformation), float(res.fitness), float(res.inlier_rmse)
    return T, fitness, rmse


def _source_levels(cloud: FrameCloud, cfg: RegistrationConfig) -> list:
    """A frame's ICP sources, one Open3D cloud per cfg.voxels level (a frame checked from several
    inits is downsampled once)."""
    pc = _o3d_cloud(cloud.points, cloud.normals)
    return [pc.voxel_down_sample(voxel) for voxel in cfg.voxels]


class _Model:
    """A registration target: frames fused at the finest ICP voxel, denoised, downsampled per level."""

    def __init__(self, cfg: RegistrationConfig):
        self.cfg = cfg
        self.fusion = VoxelFusion(cfg.voxels[-1])
        self._levels = None

    def add(self, cloud: FrameCloud, T_world_camera: np.ndarray) -> None:
        R, t = T_world_camera[:3, :3], T_world_camera[:3, 3]
        self.fusion.integrate(cloud.points @ R.T + t, cloud.normals @ R.T)
        self._levels = None

    def levels(self):
        if self._levels is None:
            m = self.fusion.result(min_frames=1)
            if len(m) > 50:
                # a denoised target halves the ICP error on ToF depth (the raw slab is wider than a voxel)
                m = m.moved(*_project_faces(m.points, m.normals, m.weights))
            nn = np.asarray(m.normals, np.float64)
            nn = nn / np.maximum(np.linalg.norm(nn, axis=1, keepdims=True), 1e-12)
            pc = _o3d_cloud(m.points, nn)
            self._levels = [pc.voxel_down_sample(v) if v > self.cfg.voxels[-1] else pc for v in self.cfg.voxels]
        return self._levels

    def __len__(self) -> int:
        return self.fusion.n_voxels


def _project_faces(points: np.ndarray, normals: np.ndarray, weights: np.ndarray, k: int = 24,
                   min_cos: float = 0.7, max_shift: float = 0.03, block: int = 50_000):
    """Each point (n, 3) pulled onto the plane through the weighted centroid of those of its k nearest
    neighbours that face its way (normals (n, 3) within acos(min_cos)), along their mean normal:
    (n, 3) points, (n, 3) unit normals. Averaging over every neighbour (what the model did before)
    pulls the two faces of a thin object (a 5 cm box, a table leg, a monitor) and a face and the floor
    it stands on together, so the target of ICP lacks the few surfaces that constrain a weak direction,
    and every frame's ICP lands off the truth by the same millimetres there (9.5 mm in
    test_a_weakly_constrained_segment_is_corrected_where_a_thin_object_constrains_it)."""
    import open3d as o3d

    nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(np.ascontiguousarray(points, np.float64)))
    nns.knn_index()     # Open3D's knn: 1.5 x faster than cKDTree's at k = 24, the same neighbours
    P, N = np.ascontiguousarray(points.T), np.ascontiguousarray(normals.T)
    p_out, n_out = np.empty_like(points), np.empty_like(normals)
    for a in range(0, len(points), block):
        rows = slice(a, min(a + block, len(points)))
        nb = nns.knn_search(o3d.core.Tensor(np.ascontiguousarray(points[rows], np.float64)),
                            min(k, len(points)))[0].numpy()
        own = normals[rows]
        # per coordinate (m, k) gathers: a quarter of the memory traffic of (m, k, 3) ones
        cos = N[0][nb] * own[:, :1] + N[1][nb] * own[:, 1:2] + N[2][nb] * own[:, 2:]
        w = weights[nb] * (cos >= min_cos)   # itself always counts
        ws = np.maximum(w.sum(axis=1), 1e-12)
        c = np.stack([(w * P[x][nb]).sum(axis=1) for x in range(3)], axis=1) / ws[:, None]
        n = np.stack([(w * N[x][nb]).sum(axis=1) for x in range(3)], axis=1)
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        d = np.clip(np.einsum("nc,nc->n", points[rows] - c, n), -max_shift, max_shift)
        p_out[rows], n_out[rows] = points[rows] - d[:, None] * n, n
    return p_out, n_out


def _plausible(T_new: np.ndarray, T_old: np.ndarray, max_m: float, max_deg: float) -> bool:
    """Did a frame's pose move at most max_m (its origin) and max_deg? Measured on the frame, not as the
    world-frame correction T_new T_old^-1, whose translation adds the turn times the frame's distance
    from the map origin (1.7 deg at 3 m read as 9 cm: seed 651 left 7 frames of a loss out whose ICP
    poses were consistent to 0.6 mm)."""
    d, a = geometry.pose_error(T_old, T_new)
    return bool(d <= max_m and np.degrees(a) <= max_deg)


# ------------------------------------------------------------------ consistency and constraint

class _WorldFrames:
    """World-frame points, normals and k-d tree of each frame at its current pose, built on demand and
    kept for the `keep` frames used last (every check looks at frames near in time, so the cost and
    memory per frame stay bounded: keeping every frame took ~3.5 MB a frame, 1.4 GB at 400 frames)."""

    def __init__(self, clouds: list[FrameCloud | None], T: np.ndarray, cfg: RegistrationConfig, keep: int = 48):
        self.clouds, self.T, self.cfg, self.keep = clouds, T, cfg, keep
        self._cache: OrderedDict[int, tuple] = OrderedDict()
        # (frame, points, pose, neighbour, its pose) -> _pair_misfit: a check, the screening and a segment's
        # pooled gain compare the same pose with the same neighbours again
        self.pairs: OrderedDict[tuple, tuple] = OrderedDict()

    def set_pose(self, i: int, T_world_camera: np.ndarray) -> None:
        self.T[i] = T_world_camera
        self._cache.pop(i, None)

    def get(self, i: int):
        if i in self._cache:
            self._cache.move_to_end(i)
            return self._cache[i]
        c, T = self.clouds[i], self.T[i]
        p = c.points @ T[:3, :3].T + T[:3, 3]
        self._cache[i] = (p, c.normals @ T[:3, :3].T, geometry.kd_tree(p))
        while len(self._cache) > self.keep:
            self._cache.popitem(last=False)
        return self._cache[i]

    def remember(self, key: tuple, value: tuple, keep: int = 20_000) -> None:
        self.pairs[key] = value
        while len(self.pairs) > keep:
            self.pairs.popitem(last=False)

    def sample(self, i: int, n: int) -> np.ndarray:
        """Up to n of frame i's camera-frame points (evenly spread over the array), (k, 3)."""
        p = self.clouds[i].points
        return p if len(p) <= n else p[np.linspace(0, len(p) - 1, n).astype(int)]


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (n, 3) arrays: np.cross's values without its axis handling, which
    cost more than the product on the thousands of small calls of _misfits."""
    return np.stack([a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1], a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
                     a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]], axis=1)


def _misfits(frames: _WorldFrames, i: int, n_points: int, poses: list[np.ndarray], neigh, cfg):
    """How far each candidate pose of frame i (its points: frames.sample(i, n_points)) is from agreeing
    with each neighbour frame: misfit (n_poses, n_neigh) metres, overlap share (n_poses, n_neigh): the
    share of the points on a neighbour's surface, and constraint (n_poses,): _constraint of the
    information summed over the neighbours.

    The misfit is the part of the point-to-plane residuals r that a pose change explains: the rms of
    r projected onto the columns of J = [(p - c) x n, n], sqrt(r^T J (J^T J)^-1 J^T r / N). Random depth
    noise barely projects (sigma * sqrt(6 / N)), a pose error does in full, and a direction the geometry
    leaves free counts for nothing. inf: fewer than consistency_min_points overlapping points. The misfit
    sees only points with a correspondence (a frame slid 30 cm along the floor fits the floor): the
    share says how much of the frame lies on the neighbour's surfaces at all."""
    src_cam = frames.sample(i, n_points)
    out = np.full((len(poses), len(neigh)), np.inf)
    share = np.zeros((len(poses), len(neigh)))
    H_sum, count = np.zeros((len(poses), 6, 6)), np.zeros(len(poses), int)
    for a_, T in enumerate(poses):
        p = None
        for k, j in enumerate(neigh):
            key = (int(i), n_points, T.tobytes(), int(j), frames.T[j].tobytes())
            hit = frames.pairs.get(key)
            if hit is None:
                p = src_cam @ T[:3, :3].T + T[:3, 3] if p is None else p
                hit = _pair_misfit(p, T[:3, 3], frames.get(j), cfg)
                frames.remember(key, hit)
            out[a_, k], share[a_, k] = hit[0], hit[1]
            if hit[2] is not None:
                H_sum[a_] += hit[2]
                count[a_] += hit[3]
    length = float(np.median(np.linalg.norm(src_cam, axis=1))) if len(src_cam) else 1.0
    return out, share, np.array([_constraint(H_sum[a], count[a], length) for a in range(len(poses))])


def _pair_misfit(p: np.ndarray, pivot: np.ndarray, neighbour: tuple, cfg) -> tuple:
    """_misfits of the world points p (n, 3) of one pose (its origin `pivot`) with one neighbour frame
    (world points, normals, k-d tree): (misfit m, overlap share, information (6, 6) or None, count)."""
    q, nq, tree = neighbour
    dist, idx = tree.query(p, distance_upper_bound=cfg.consistency_radius_m)
    h = np.flatnonzero(np.isfinite(dist))
    j, ph = idx[h], p[h]
    n = nq[j]
    r = np.einsum("ij,ij->i", n, ph - q[j])
    ok = np.flatnonzero(np.abs(r) <= cfg.consistency_tau_m)
    share = len(ok) / max(len(p), 1)
    if len(ok) < cfg.consistency_min_points:
        return np.inf, share, None, 0
    n_ok = n[ok]
    J = np.concatenate([_cross(ph[ok] - pivot, n_ok), n_ok], axis=1)
    H = J.T @ J
    b = J.T @ r[ok]
    Hr = H + 1e-9 * np.trace(H) * np.eye(6)
    return float(np.sqrt(max(b @ np.linalg.solve(Hr, b), 0.0) / len(ok))), share, H, len(ok)


def _information(src_cam: np.ndarray, T: np.ndarray, target_p: np.ndarray, target_n: np.ndarray, tree,
                 pivot: np.ndarray, max_dist: float):
    """Point-to-plane information of a pose perturbation (rotation about `pivot`, then translation, in
    the world frame): H (6, 6) = sum J^T J with J = [(p - pivot) x n, n] over the correspondences, their
    count, and the rms residual. (Open3D's get_information_matrix_from_point_clouds is point-to-point:
    it calls a plane's sliding direction constrained, which is what must be seen here.)"""
    p = src_cam @ T[:3, :3].T + T[:3, 3]
    dist, idx = tree.query(p, distance_upper_bound=max_dist)
    h = np.isfinite(dist)
    if h.sum() < 6:
        return np.zeros((6, 6)), 0, np.inf
    n = target_n[idx[h]]
    J = np.concatenate([_cross(p[h] - pivot, n), n], axis=1)
    res = np.einsum("ij,ij->i", n, p[h] - target_p[idx[h]])
    return J.T @ J, int(h.sum()), float(np.sqrt(np.mean(res ** 2)))


def _constraint(H: np.ndarray, count: int, length: float) -> float:
    """Smallest eigenvalue of the per-correspondence information, rotation scaled by `length` (a turn
    of 1/length rad moves points as far as 1 m of translation): 0 = a direction the geometry leaves
    free (a plane, a corridor), 1/6 = fully isotropic."""
    if count == 0:
        return 0.0
    S = np.diag([1 / length] * 3 + [1.0] * 3)
    return float(np.linalg.eigvalsh(S @ H @ S / count)[0])


def _weak_sigma(H: np.ndarray, rss: float, count: int, length: float, correlated: float) -> float:
    """Standard deviation (m) of a pose correction in its least constrained direction (rotation scaled
    by `length`, as in _constraint) from the point-to-plane information H of `count` correspondences
    whose squared residuals sum to rss; `correlated` neighbouring points count as one observation
    (ToF noise is smooth over a few pixels). Reported (sigma_mm), not a gate: it counts noise only, and
    ICP that stops short along a weak direction, or depth inconsistent at the true poses (the real
    Kinect slice), errs by far more than it says. (So a direction it already calls less certain than
    a jump frame's prior keeps the prior: _keep_prior_where_weak.)"""
    return float(_direction_sigmas(H, rss, count, length, correlated)[0][0])


def _direction_sigmas(H: np.ndarray, rss: float, count: int, length: float, correlated: float):
    """_weak_sigma of every eigen-direction of the scaled information: sigma (6,) m, least constrained
    first (inf where nothing constrains it), the directions V (6, 6) (columns, in the scaled twist) and
    the scaling S (6, 6) (rotation by `length`)."""
    S = np.diag([1 / length] * 3 + [1.0] * 3)
    lam, V = np.linalg.eigh(S @ H @ S)
    if count <= 6:
        return np.full(6, np.inf), V, S
    sigma = np.where(lam > 0, np.sqrt(rss / count * max(correlated, 1.0) / np.where(lam > 0, lam, 1.0)), np.inf)
    return sigma, V, S


# ------------------------------------------------------------------ the decisions

ANCHORS = ("tracker", "verified", "segment")    # statuses of frames at a tracker pose (corrected or not)


@dataclass
class _State:
    priors: object
    clouds: list
    cfg: RegistrationConfig
    have: np.ndarray
    frames: _WorldFrames
    trusted: np.ndarray
    status: list[str]
    reason: list[str]
    fitness: np.ndarray
    notes: dict = field(default_factory=dict)     # frame -> figures of its check
    corrections: dict = field(default_factory=dict)  # segment -> (4, 4) its applied correction (identity: none needed)
    carried: dict = field(default_factory=dict)   # unconfirmed segment -> (4, 4) correction of its neighbour toward the map frame
    steps: dict = field(default_factory=dict)     # step segment -> (earlier segment, (6,) twist): its correction (_apply_correction)
    floor: float = np.nan                          # typical misfit (m) of trusted frames with their neighbours
    overlap: float = np.nan                        # typical overlap share of trusted frames with their neighbours
    constraint_typical: float = np.nan             # typical pair constraint of trusted frames at their poses
    segment: np.ndarray | None = None              # (m,) segment labels, boundaries the depth sees no bias at merged
    models: OrderedDict = field(default_factory=OrderedDict)  # neighbour frames and poses -> ICP target levels, k-d tree (_model_levels)
    unconfirmed: set = field(default_factory=set)  # segments whose bias the depth neither confirmed nor ruled out
    keypoints: object = None                       # frame -> pipelines.texture.Keypoints or None, made when asked (_texture_vote)

    def __post_init__(self):
        if self.segment is None:
            self.segment = np.asarray(self.priors.segment, int).copy()

    @property
    def T(self) -> np.ndarray:
        return self.frames.T

    def neighbours(self, i: int) -> np.ndarray:
        """The trusted frames nearest frame i in time (not i itself), at most cfg.neighbours, of which the
        nearest half (rounded up) are anchors: frames at a tracker pose (kept, verified, or moved by a
        confirmed segment correction), not at one single-frame ICP gave. Without anchors a run of
        repairs registers each frame to the ones repaired before it and drifts (seed 601: 21 chained
        repairs, 9.7 growing to 18.1 mm)."""
        c = np.flatnonzero(self.trusted)
        c = c[c != i]
        c = c[np.argsort(np.abs(self.priors.t[c] - self.priors.t[i]), kind="stable")]
        k = self.cfg.neighbours
        anchored = np.array([self.status[j] in ANCHORS for j in c], bool)
        pick = np.zeros(len(c), bool)
        pick[np.flatnonzero(anchored)[:(k + 1) // 2]] = True
        pick[np.flatnonzero(~pick)[:k - int(pick.sum())]] = True
        return c[pick]

    def accept_level(self) -> float:
        """Misfit (m) up to which a pose agrees with its neighbours: a few times the trusted frames' own."""
        return max(self.cfg.accept_factor * self.floor, self.cfg.accept_min_m)

    def consistent(self, cost: float, share: float, share_ref: float | None = None) -> bool:
        """A pose agrees with its neighbours: the misfit of the overlapping points is small and the
        frame overlaps them about as much as share_ref (the best of the poses ICP found for it; default
        the trusted frames' typical share, stricter on real data where overlap varies with the motion)."""
        ref = self.overlap if share_ref is None else share_ref
        enough = not np.isfinite(ref) or share >= self.cfg.overlap_ratio * ref
        return bool(np.isfinite(cost) and cost <= self.accept_level() and enough)


def _check_frame(st: _State, i: int, T_prior: np.ndarray | None, inits: list[np.ndarray],
                 neigh: np.ndarray | None = None) -> dict:
    """ICP of frame i to its trusted neighbours (default st.neighbours) from each init; the best result
    (lowest consistency cost) with its cost against the prior, the neighbours it clearly improves on and
    its constraint."""
    cfg = st.cfg
    neigh = st.neighbours(i) if neigh is None else neigh
    out = {"neighbours": len(neigh), "T": None, "cost_prior": np.nan, "cost": np.nan, "improved": 0,
           "compared": 0, "constraint": 0.0, "constraint_pairs": 0.0, "constraint_prior": 0.0,
           "sigma_mm": np.inf, "fitness": 0.0}
    if len(neigh) == 0:
        return out
    if T_prior is not None and _at_floor(st, i, T_prior, neigh, out):
        return out
    levels, tree = _model_levels(st, neigh)
    results = _icp_inits(st, i, _source_levels(st.clouds[i], cfg), levels, inits, neigh)
    poses = ([T_prior] if T_prior is not None else []) + [r[0] for r in results]
    costs, shares, cons = _misfits(st.frames, i, cfg.consistency_points, poses, neigh, cfg)
    med, med_share = np.median(costs, axis=1), np.median(shares, axis=1)
    k0 = 1 if T_prior is not None else 0
    b = int(np.argmin(med[k0:]))
    T_best, fit = results[b][0], results[b][1]
    st.fitness[i] = fit
    pts, nrm = np.asarray(levels[-1].points), np.asarray(levels[-1].normals)
    pivot = T_best[:3, 3]
    H, count, rms = _information(st.clouds[i].points, T_best, pts, nrm, tree, pivot,
                                 cfg.distance_factor * cfg.voxels[-1])
    length = float(np.median(np.linalg.norm(st.clouds[i].points, axis=1))) if len(st.clouds[i].points) else 1.0
    out.update(T=T_best, cost=float(med[k0 + b]), share=float(med_share[k0 + b]), fitness=fit, length=length,
               share_ref=float(np.max(med_share)),
               constraint_pairs=float(cons[k0 + b]),
               constraint=_constraint(H, count, length), H=H, count=count, pivot=pivot)
    out["rss"] = rms ** 2 * count if count else 0.0
    out["sigma_mm"] = 1000 * _weak_sigma(H, out["rss"], count, length, cfg.correlated_points)
    if T_prior is not None:
        cp, cb = costs[0], costs[k0 + b]
        ok = np.isfinite(cb)
        # a neighbour counts when ICP cuts the misfit clearly and the prior's was above the typical one
        better = (cb <= cfg.improve_ratio * cp) & (cp > 1.5 * st.floor)
        out.update(cost_prior=float(med[0]), share_prior=float(med_share[0]), constraint_prior=float(cons[0]),
                   compared=int(ok.sum()), improved=int((better & ok).sum()))
    return out


def _model_levels(st: _State, neigh: np.ndarray) -> tuple[list, cKDTree]:
    """The ICP target levels of the neighbour frames `neigh` at their current poses (_Model) and the
    k-d tree of the finest (for _information), kept for
    the last few neighbour sets: frames checked one after another (a segment's votes, a run of
    suspects left out) often have the same neighbours, and the model is most of a check's cost."""
    key = tuple((int(j), st.T[j].tobytes()) for j in neigh)
    if key in st.models:
        st.models.move_to_end(key)
        return st.models[key]
    model = _Model(st.cfg)
    for j in neigh:
        model.add(st.clouds[j], st.T[j])
    levels = model.levels()
    st.models[key] = levels, geometry.kd_tree(np.asarray(levels[-1].points))
    while len(st.models) > 4:
        st.models.popitem(last=False)
    return st.models[key]


def _icp_inits(st: _State, i: int, src, levels, inits: list[np.ndarray], neigh: np.ndarray) -> list[tuple]:
    """ICP from each init at the coarsest level; only the most consistent of them (median misfit with
    the neighbours) is refined through the finer levels (inits in one basin converge together, inits
    in different basins differ by centimetres, which the coarse level shows)."""
    cfg = st.cfg
    if len(inits) == 1 or len(cfg.voxels) == 1:
        return [icp(src, levels, T0, cfg) for T0 in inits]
    coarse = [icp(src, levels, T0, cfg, slice(0, 1)) for T0 in inits]
    costs, _, _ = _misfits(st.frames, i, cfg.consistency_points // 3, [c[0] for c in coarse], neigh, cfg)
    b = int(np.argmin(np.median(costs, axis=1)))
    return [icp(src, levels, coarse[b][0], cfg, slice(1, None))]


def _at_floor(st: _State, i: int, T_prior: np.ndarray, neigh: np.ndarray, out: dict) -> bool:
    """The cheap check first: is the prior already as consistent as trusted frames are with each other?
    A neighbour counts as improved by ICP only where the prior's misfit is above 1.5 floors, so when
    at most min_neighbours - 1 of them are (no overlap counts as above) no ICP result could be clearly
    better, and the decision is the prior's consistency: fills `out` and says so, without ICP."""
    costs, shares, cons = _misfits(st.frames, i, st.cfg.consistency_points, [T_prior], neigh, st.cfg)
    above = int(np.sum(~(costs[0] <= 1.5 * st.floor)))
    cost, share = float(np.median(costs[0])), float(np.median(shares[0]))
    if above >= st.cfg.min_neighbours or not st.consistent(cost, share):
        return False
    out.update(T=T_prior, cost=cost, share=share, cost_prior=cost, share_prior=share, share_ref=share,
               constraint_pairs=float(cons[0]),
               constraint_prior=float(cons[0]),
               compared=int(np.isfinite(costs[0]).sum()), improved=0, icp="skipped: prior at the floor")
    return True


def _constrained(st: _State, c_pairs: float, c_model: float = np.nan) -> bool:
    """Is a single frame's pose constrained in every direction? c_pairs: the constraint of its
    information with its neighbour frames (_misfits), the measure the trusted frames have too; c_model:
    against the fused model (_check_frame). Constrained: absolutely (c_model >= min_constraint) or as
    well as the scene's trusted frames are observed (c_pairs >= constraint_ratio of their median: a
    cell seen as a floor and a fence constrains every frame less), never with c_pairs below
    constraint_floor (a plane, a corridor: a direction left free). (Also counting a pose whose
    _weak_sigma is at most 2 mm as constrained was tried: on the 160-frame bench session it let 12
    single-frame repairs ~30 mm off through, judged against neighbours that shared their error.)"""
    cfg = st.cfg
    if not c_pairs >= cfg.constraint_floor:
        return False
    if c_model >= cfg.min_constraint:
        return True
    return bool(np.isfinite(st.constraint_typical) and c_pairs >= cfg.constraint_ratio * st.constraint_typical)


def _clearly_better(st: _State, r: dict) -> bool:
    """ICP improves the consistency with several trusted frames and is constrained in every direction."""
    return _improves(st, r) and _constrained(st, r["constraint_pairs"], r["constraint"])


def _improves(st: _State, r: dict) -> bool:
    """ICP improves the consistency with several trusted frames (constrained or not)."""
    need = max(st.cfg.min_neighbours, int(np.ceil(0.6 * r["compared"])))
    return bool(r["compared"] >= st.cfg.min_neighbours and r["improved"] >= need
                and st.consistent(r["cost"], r["share"], r["share_ref"]))


def _loo_scores(st: _State, idx: np.ndarray, pool: np.ndarray | None = None):
    """(len(idx),) median misfit (m), overlap share and constraint of each frame of idx at its current
    pose with its nearest frames in time of `pool` (default: the trusted frames), itself left out;
    misfit nan where nothing overlaps."""
    cfg = st.cfg
    score, share, cons = np.full(len(idx), np.nan), np.full(len(idx), np.nan), np.full(len(idx), np.nan)
    for k, i in enumerate(idx):
        if pool is None:
            neigh = st.neighbours(i)
        else:
            c = pool[pool != i]
            neigh = c[np.argsort(np.abs(st.priors.t[c] - st.priors.t[i]), kind="stable")][:cfg.neighbours]
        if len(neigh):
            c, sh, cp = _misfits(st.frames, i, cfg.consistency_points, [st.T[i]], neigh, cfg)
            cons[k] = cp[0]
            share[k] = np.median(sh[0])
            if np.isfinite(c[0]).any():
                score[k] = np.median(c[0][np.isfinite(c[0])])
    return score, share, cons


def _screen(st: _State, idx: np.ndarray) -> None:
    """Leave-one-out consistency of trusted frames idx at their poses; a frame clearly worse than the
    typical trusted frame loses its trust (its tracker pose will be checked like a hinted one)."""
    cfg = st.cfg
    score, share, cons = _loo_scores(st, idx)
    if not np.isfinite(st.floor):
        fin = score[np.isfinite(score)]
        st.floor = float(np.median(fin)) if len(fin) else cfg.accept_min_m
    if not np.isfinite(st.overlap) and np.isfinite(share).any():
        st.overlap = float(np.nanmedian(share))
    if not np.isfinite(st.constraint_typical) and np.isfinite(cons).any():
        st.constraint_typical = float(np.nanmedian(cons))
    for k, i in enumerate(idx):
        st.notes[int(i)] = {"misfit_mm": float(1000 * score[k]) if np.isfinite(score[k]) else None,
                            "overlap": float(share[k]), "constraint_pairs": float(cons[k])}
        if np.isfinite(score[k]) and score[k] > max(cfg.screen_factor * st.floor, cfg.screen_min_m):
            st.trusted[i] = False
            st.status[i] = "pending"
            st.reason[i] = f"inconsistent with the trusted frames ({score[k] / st.floor:.1f} x typical)"


def _merge_boundaries(st: _State) -> list[dict]:
    """Merge segment boundaries the depth sees no bias at, before a map frame is chosen (a boundary is
    a hint: a step at the end of a hold, a long jump, a loss that came back in the same frame).

    The typical misfit of tracker poses within one segment (healthy frames with their neighbours of the
    same segment) is the floor; a boundary is merged when the healthy frames of the later side nearest
    it are, at their tracker poses, as consistent with the earlier side as frames within a segment are
    (every one within 1.5 floors: no ICP could then count as a clear improvement, see _check_frame)."""
    cfg = st.cfg
    healthy = st.priors.healthy & st.have
    ids = sorted(set(st.segment.tolist()))
    within = [_loo_scores(st, ix, ix) for s in ids
              if len(ix := np.flatnonzero(healthy & (st.segment == s))) >= 2]
    fin = np.concatenate([w[0] for w in within]) if within else np.zeros(0)
    fin = fin[np.isfinite(fin)]
    if len(fin) == 0:
        return []
    st.floor = float(np.median(fin))
    st.overlap = float(np.nanmedian(np.concatenate([w[1] for w in within])))
    st.constraint_typical = float(np.nanmedian(np.concatenate([w[2] for w in within])))
    level = max(1.5 * st.floor, cfg.accept_min_m)
    merged, cur = [], ids[0]
    for s in ids[1:]:
        left = np.flatnonzero(healthy & (st.segment == cur))
        members = np.flatnonzero(st.segment == s)
        right = np.flatnonzero(healthy & (st.segment == s))
        right = right[np.argsort(np.abs(right - members[0]), kind="stable")][:cfg.segment_frames]
        sc, sh, cn = _loo_scores(st, right, left) if len(left) and len(right) else (np.zeros(0),) * 3
        ok = sc[np.isfinite(sc)]
        # (consistent says nothing where the geometry leaves a direction free: _prior_stands)
        if len(ok) >= cfg.min_neighbours and len(ok) >= 0.6 * len(right) and np.all(ok <= level) \
                and np.all(sh >= cfg.overlap_ratio * st.overlap) \
                and all(_constrained(st, float(c)) for c in cn[np.isfinite(sc)]):
            st.segment[members] = cur
            merged.append({"segment": int(s), "status": "no bias", "merged_into": int(cur),
                           "frames": int(len(members)), "healthy": int(len(right)),
                           "misfit_mm": float(1000 * np.max(ok)), "floor_mm": float(1000 * st.floor),
                           "correction_m": 0.0, "correction_deg": 0.0})
        else:
            cur = s
    return merged


def _reference_segment(st: _State, exclude: frozenset = frozenset()) -> int:
    """The map frame: the tracking frame of the first frames (segment 0) by contract, unless it has
    fewer than 2 healthy frames after the merges (then the earliest segment with 2, with a warning;
    with a reference tracker the one with most). With a
    static reference tracker (priors.referenced) a segment begun by an unreturned step of the camera's
    tracker is never the map frame: the reference cancels changes of tracking frame, so a step it did
    not see is the camera tracker's own fault (bench/eval_reference.py --pair 311 9311 took one)."""
    pri = st.priors
    healthy = pri.healthy & st.have
    counts = {int(s): int((healthy & (st.segment == s)).sum()) for s in sorted(set(st.segment.tolist()))
              if int(s) not in exclude}
    allowed = {s: n for s, n in counts.items() if not pri.referenced or pri.segment_cause(s) != "step"}
    if pri.referenced and max(allowed.values(), default=0) < 2:
        warn("with the reference tracker, only segments after an unreturned step of the camera's tracker "
             "have 2 healthy frames; one of them is the map frame")
        allowed = counts
    if allowed.get(0, 0) >= 2:
        ref = 0
    elif pri.referenced:
        ref = max(allowed, key=allowed.get, default=None)
    else:
        # the earliest segment with 2 healthy frames: every loss or step after it may add a bias, so it is
        # the tracking frame nearest the first one (the one with most frames, after 2 unreturned steps of
        # 40 and 4 mm, put seed 803's whole map 49 mm off)
        ref = min((s for s, n in allowed.items() if n >= 2), default=None)
    if ref is None or counts[ref] < 2:
        why = (f"; the healthy frames of segment(s) {', '.join(str(x) for x in sorted(exclude))} disagree with "
               "each other") if exclude else ""
        raise ScanmapError(f"no healthy stretch in the tracker stream: of {len(pri.t)} frames "
                           f"{int(healthy.sum())} have a pose without a fault hint (need 2 in one segment{why})")
    if ref != 0:
        warn(f"too few healthy frames before the first loss of tracking; segment {ref} is the map frame")
    return ref


def _carried_correction(st: _State, s: int, ref: int) -> np.ndarray | None:
    """The correction applied to the segment next to s on the map frame's side (identity for the map
    frame or a segment without bias; None when that one is unconfirmed): a tracker that re-solves
    after every loss can carry the earlier biases into the next tracking frame, so segment s's bias
    from the map frame is that correction and its own step (a second loss took 2 x 45 mm beyond
    max_correction_m: seed 652's segment 3, 7 frames out)."""
    k = _carried_segment(st, s, ref)
    return None if k is None else st.corrections[k]


def _carried_segment(st: _State, s: int, ref: int) -> int | None:
    """The segment next to s on the map frame's side, if its correction is known (_carried_correction)."""
    ids = sorted(set(st.segment.tolist()) | set(st.corrections))
    side = [k for k in ids if (ref <= k < s if s > ref else s < k <= ref)]
    if not side:
        return None
    k = max(side) if s > ref else min(side)
    return k if k in st.corrections else None


def _map_frame(st: _State) -> int:
    """Choose the map frame's segment (_reference_segment) and trust its healthy frames that agree with
    each other (_screen). When fewer than 2 of them do (an IMU stretch the stream analysis missed drifted
    seed 660's 5 first frames by up to 35 mm), the next candidate segment is the map frame, with a
    warning, instead of no frame to check the others against."""
    tried: set[int] = set()
    while True:
        ref = _reference_segment(st, frozenset(tried))
        first = np.flatnonzero(st.priors.healthy & st.have & (st.segment == ref))
        st.trusted[first] = True
        for i in first:
            st.status[i] = "tracker"
        _screen(st, first)
        if st.trusted.sum() >= 2:
            st.corrections[ref] = np.eye(4)
            return ref
        warn(f"the healthy frames of segment {ref} disagree with each other; another segment is the map frame")
        st.trusted[first] = False
        for i in first:
            st.status[i] = "pending"
        tried.add(ref)


def _segment_votes(st: _State, near: np.ndarray, pivot: np.ndarray, C_prev: np.ndarray | None = None,
                   pool: np.ndarray | None = None) -> dict:
    """Frames near a segment boundary vote: "bias" (ICP from the prior, the prior moved by the
    neighbouring segment's correction C_prev or the bridged pose clearly more consistent, a
    plausible move from the prior or from the prior moved by C_prev) or "none" (the tracker pose
    consistent and ICP clearly better with fewer than min_neighbours neighbours). Each bias vote keeps
    its correction and its information about `pivot`. Checked against the trusted frames nearest in
    time, or with `pool` against those of pool nearest in view (_nearest_in_view)."""
    cfg = st.cfg
    v = {"bias": [], "none": 0, "votes": [], "weak": [], "fits": [], "checked": []}
    C_guess = np.eye(4)
    carried = C_prev is not None and not _same_pose(C_prev, np.eye(4), cfg)
    for i in near:
        bridge = _bridge(st, i)
        starts = [st.T[i]] + ([C_prev @ st.T[i]] if carried else [])
        inits = starts + ([C_guess @ st.T[i]] if v["votes"] else []) + ([bridge] if bridge is not None else [])
        neigh = None if pool is None else _nearest_in_view(st, pool, st.T[i], cfg.neighbours)
        r = _check_frame(st, i, st.T[i], inits, neigh)
        v["fits"].append(r["fitness"])
        if r["T"] is None:
            continue
        v["checked"].append({"frame": int(i), "misfit_prior_mm": 1000 * r["cost_prior"], "misfit_mm": 1000 * r["cost"],
                             "improved": r["improved"], "compared": r["compared"], "constraint": r["constraint"]})
        Ci = r["T"] @ geometry.invert(st.T[i])
        vote = {"frame": int(i), "C": Ci, "H": _shift_information(r["H"], r["pivot"], pivot) if "H" in r else None,
                "count": r.get("count", 0), "rss": r.get("rss", 0.0), "pairs": r["constraint_pairs"]}
        plausible = any(_plausible(r["T"], T0, cfg.max_correction_m, cfg.max_correction_deg) for T0 in starts)
        if _clearly_better(st, r) and plausible:
            v["bias"].append(int(i))
            v["votes"].append(vote)
            C_guess = Ci
        elif plausible and vote["H"] is not None and _improves(st, r):
            v["weak"].append(vote)      # clearly better where the geometry holds it (_partial_segment)
        elif st.consistent(r["cost_prior"], r["share_prior"], r["share_ref"]) and r["improved"] < cfg.min_neighbours \
                and _constrained(st, r["constraint_prior"]) and not _contradicted(st, r, st.T[i]):
            v["none"] += 1
    return v


def _boundary_votes(st: _State, ref: int, near: np.ndarray, pivot: np.ndarray, C_prev: np.ndarray | None) -> dict:
    """The votes of a segment's boundary frames `near` (_segment_votes), checked against the map frame's
    own frames at their tracker poses nearest them in view; against the trusted frames nearest in time
    (corrected segments' too) where that decides nothing (fewer than min_neighbours votes either way).
    A correction measured against frames another correction placed inherits that one's error (seed
    47141: segment 2, 6 agreeing votes at constraint 0.0028, checked against segment 1's frames 2-3 mm
    off, was corrected 6 mm off on all its 37 frames)."""
    cfg = st.cfg
    own = np.flatnonzero(st.trusted & (st.segment == ref) & np.isin(st.status, ("tracker", "verified")))
    if len(own) >= cfg.neighbours:
        v = _segment_votes(st, near, pivot, C_prev, own)
        if len(v["bias"]) >= cfg.min_neighbours or v["none"] >= cfg.min_neighbours:
            return v
    return _segment_votes(st, near, pivot, C_prev)


def _pooled_gain(st: _State, frames: list[int], C: np.ndarray) -> tuple[float, float]:
    """How the correction C changes the checked frames' misfits with their neighbours: the share of
    frames it lowers and the median ratio (after / before)."""
    cfg = st.cfg
    ratios = []
    for i in frames:
        c, _, _ = _misfits(st.frames, i, cfg.consistency_points, [st.T[i], C @ st.T[i]],
                           st.neighbours(i), cfg)
        before, after = np.median(c[0]), np.median(c[1])
        if np.isfinite(before) and np.isfinite(after) and before > 0:
            ratios.append(after / before)
    if not ratios:
        return 0.0, np.inf
    r = np.array(ratios)
    return float(np.mean(r < 1.0)), float(np.median(r))


def _agreeing_votes(st: _State, votes: list[dict]) -> list[dict]:
    """The bias votes whose corrections agree, on their own frames, within vote_agree_m / vote_agree_deg
    with the vote that agrees best with the others (the medoid). Information weighting does not guard
    the fused correction against one wrong vote along a direction the geometry constrains weakly: all
    votes are weak there, so a frame that slid 51 mm along a wall (ICP from a bridged init, seen by its
    misfit as well as the truth) moved the whole segment 6 mm (test_a_weakly_constrained_segment_...)."""
    cfg = st.cfg
    D = np.zeros((len(votes), len(votes)))
    for a, va in enumerate(votes):
        for b, vb in enumerate(votes):
            T_b = st.T[vb["frame"]]
            d, ang = geometry.pose_error(va["C"] @ T_b, vb["C"] @ T_b)
            D[a, b] = max(d / cfg.vote_agree_m, np.degrees(ang) / cfg.vote_agree_deg)
    k = int(np.argmin(np.median(D, axis=1)))
    return [votes[j] for j in range(len(votes)) if D[k, j] <= 1.0]


def _segment_correction(st: _State, info: dict, votes: list[dict], pivot, near):
    """The fused correction C of the votes' information-weighted twists about pivot, its size, and in
    `info` its constraint, its sigma in the weakest direction and its pooled gain (_pooled_gain) on the
    checked frames."""
    H, count = sum(x["H"] for x in votes), sum(x["count"] for x in votes)
    x = np.linalg.lstsq(H, np.sum([x["H"] @ _twist(x["C"], pivot) for x in votes], axis=0), rcond=None)[0]
    C = _from_twist(x, pivot)
    length = float(np.median(np.linalg.norm(st.clouds[near[0]].points, axis=1)))
    d, a = geometry.pose_error(np.eye(4), C)
    better, ratio = _pooled_gain(st, [c["frame"] for c in info["checked"]], C)
    info.update(constraint=_constraint(H, count, length), correction_m=float(d), correction_deg=float(np.degrees(a)),
                sigma_mm=1000 * _weak_sigma(H, sum(x["rss"] for x in votes), count, length, st.cfg.correlated_points),
                pooled_better=better, pooled_ratio=ratio, pooled_frames=len(votes))
    return C, d, a


def _confirm_segment(st: _State, s: int, ref: int) -> dict:
    """Is there a switching bias at the start of segment s? Frames nearest the boundary vote
    (_segment_votes); the bias votes' fused correction is applied when it is constrained and lowers the
    misfit of most checked frames clearly (pooled: a single frame's ICP on real depth is noisy)."""
    cfg, pri = st.cfg, st.priors
    members = np.flatnonzero(st.segment == s)
    idx = np.flatnonzero(pri.healthy & st.have & (st.segment == s))
    info = {"segment": int(s), "frames": int(len(members)), "healthy": int(len(idx))}
    if len(idx) == 0 or not st.trusted.any():
        info["status"] = "no healthy frames"
        return info
    edge = members[0] if s > ref else members[-1]
    near = idx[np.argsort(np.abs(idx - edge), kind="stable")][:cfg.segment_frames]
    pivot = st.T[near, :3, 3].mean(axis=0)
    C_prev = _carried_correction(st, s, ref)
    v = _boundary_votes(st, ref, near, pivot, C_prev)
    votes_bias, votes_none = v["bias"], v["none"]
    info.update(checked=v["checked"], frames_registered=len(votes_bias), frames_consistent=votes_none,
                fitness=float(np.mean(v["fits"])) if v["fits"] else 0.0)
    # (pooling every checked frame's correction when no single vote is clear was tried: on the real
    # slice it applied a wrong 39 mm / 1.4 deg correction at a pooled ratio of 0.799; not done)
    agree = _agreeing_votes(st, v["votes"]) if len(votes_bias) >= cfg.min_neighbours else []
    info["frames_agreeing"] = len(agree)
    if len(agree) >= cfg.min_neighbours:
        C = _segment_correction(st, info, agree, pivot, near)[0]      # its size: _trust_corrected
        # (a gate on the correction's sigma in its weakest direction, _weak_sigma, instead of the
        # per-correspondence constraint was tried: it fused a wrong 9.5 mm correction at sigma 2 mm in
        # test_a_weakly_constrained_segment_is_not_fused_at_a_wrong_correction, where ICP stops short
        # along the weak direction, a bias no noise model sees)
        if info["pooled_better"] >= 0.6 \
                and info["pooled_ratio"] <= cfg.pooled_ratio and not _same_pose(C, np.eye(4), cfg) \
                and _constrained(st, float(np.median([x["pairs"] for x in agree])), info["constraint"]):
            _trust_corrected(st, s, ref, C, pivot, members, idx, info, f"confirmed by {len(agree)} frames")
            return info
    if votes_none >= cfg.min_neighbours and votes_none >= len(votes_bias):
        info.update(status="no bias", correction_m=0.0, correction_deg=0.0)
        st.corrections[s] = np.eye(4)
        st.trusted[idx] = True
        for i in idx:
            st.status[i] = "tracker"
        _screen(st, idx)
        return info
    if _partial_segment(st, s, ref, v, pivot, members, idx, near, C_prev, info):
        return info
    if _texture_decides(st, s, ref, info, idx, members, pivot):
        return info
    info["status"] = "unconfirmed"
    st.unconfirmed.add(int(s))
    if C_prev is not None and not _same_pose(C_prev, np.eye(4), cfg):
        st.carried[s] = C_prev
    warn(f"segment {s}: the depth neither confirms nor rules out a switching bias "
         f"({len(votes_bias)} frames for, {votes_none} against); its frames are checked one by one")
    for i in idx:
        st.reason[i] = "in a segment whose bias the depth could not confirm"
    return info


def _trust_corrected(st: _State, s: int, ref: int, C: np.ndarray, pivot: np.ndarray, members: np.ndarray,
                     idx: np.ndarray, info: dict, how: str) -> None:
    """Apply segment s's correction C (_apply_correction), trust its healthy frames idx and screen them."""
    d, a = geometry.pose_error(np.eye(4), C)
    info["status"] = "corrected"
    info.update(_apply_correction(st, s, ref, C, pivot, members))
    for i in idx:
        st.trusted[i], st.status[i] = True, "segment"
        st.reason[i] = f"switching bias {1000 * d:.1f} mm / {np.degrees(a):.2f} deg {how}"
    _screen(st, idx)


def _partial_segment(st: _State, s: int, ref: int, v: dict, pivot: np.ndarray, members: np.ndarray,
                     idx: np.ndarray, near: np.ndarray, C_prev: np.ndarray | None, info: dict) -> bool:
    """Segment s corrected in the directions its votes' pooled information constrains, the tracker's
    pose kept in the others (pipelines.segment_partial), when the votes that ICP made clearly more
    consistent but not constrained in every direction (v["weak"], with the bias votes) agree there and
    their correction cuts the checked frames' misfits (_pooled_gain, as for a full correction). Where the
    frames near the boundary (`near`) leave a direction too weak, frames spread over the rest of the
    segment's healthy frames (idx) vote too, against the trusted frames nearest them in view: a loss's bias is
    one rigid transform, and they see other surfaces.
    (Seed 89195: the weakest direction held at 0.0005-0.001 per point, true bias 5-11 mm along it, the
    votes 4-35 mm: the tracker's pose there is not to be kept.)"""
    cfg, votes = st.cfg, v["votes"] + v["weak"]
    if len(v["weak"]) == 0 or len(votes) < cfg.min_neighbours:
        return False
    length = float(np.median(np.linalg.norm(st.clouds[votes[0]["frame"]].points, axis=1)))

    def pool(votes):
        return constrained_correction([x["H"] for x in votes], [_twist(x["C"], pivot) for x in votes],
                                      [x["count"] for x in votes], length, cfg.min_constraint, cfg.constraint_floor,
                                      cfg.vote_agree_m, cfg.bias_min_m, cfg.min_neighbours)
    p, rest = pool(votes), np.setdiff1d(idx, near)
    if p["x"] is None and len(rest):
        far = rest[np.unique(np.linspace(0, len(rest) - 1, min(cfg.segment_frames, len(rest))).round().astype(int))]
        w = _segment_votes(st, far, pivot, C_prev, np.flatnonzero(st.trusted))
        info["partial_first"] = p["why"]
        votes, v = votes + w["votes"] + w["weak"], {**v, "checked": v["checked"] + w["checked"]}
        p = pool(votes)
    info.update(partial_directions=p["strong"], partial_constraint=p["constraint"],
                partial_votes=len(p["votes"]), partial_weak_move_mm=p["weak_move_mm"])
    if p["x"] is None:
        info["partial_refused"] = p["why"]
        return False
    C = _from_twist(p["x"], pivot)
    better, ratio = _pooled_gain(st, [c["frame"] for c in v["checked"]], C)
    info.update(partial_pooled_better=better, partial_pooled_ratio=ratio)
    if not (better >= 0.6 and ratio <= cfg.pooled_ratio) or _same_pose(C, np.eye(4), cfg):
        info["partial_refused"] = f"no clear gain ({better:.2f} of the frames better, median ratio {ratio:.2f})"
        return False
    d, a = geometry.pose_error(np.eye(4), C)
    info.update(correction_m=float(d), correction_deg=float(np.degrees(a)), frames_agreeing=len(p["votes"]))
    _trust_corrected(st, s, ref, C, pivot, members, idx, info,
                     f"corrected in the {p['strong']} of 6 directions the depth constrains, the tracker's pose "
                     f"kept in the others ({len(p['votes'])} frames agree)")
    return True


def _texture_decides(st: _State, s: int, ref: int, info: dict, idx: np.ndarray, members: np.ndarray,
                     pivot: np.ndarray) -> bool:
    """The last vote on segment s's bias, where the depth's did not decide: its healthy frames' keypoints
    pooled against trusted frames' (pipelines.texture: points fix what planes leave free). Its correction
    is applied when decisive (every direction fixed, the two halves of the frames agreeing), not noise
    (_same_pose) and the depth does not speak against it (the checked frames' pooled misfit no higher)."""
    cfg = st.cfg
    vote = _texture_vote(st, idx, pivot)
    if vote is None:
        return False
    info["texture"] = vote.summary()
    if not decisive(vote, cfg, cfg.min_neighbours) or _same_pose(vote.fit.C, np.eye(4), cfg):
        return False
    frames = [c["frame"] for c in info["checked"]] or list(idx[:cfg.segment_frames])
    better, ratio = _pooled_gain(st, frames, vote.fit.C)
    after = _misfit_after(st, frames, vote.fit.C)
    info["texture"].update(pooled_better=better, pooled_ratio=ratio, misfit_after_mm=1000 * after)
    # along a direction the depth leaves free the misfit is at its noise either way (ratio 1.8 of
    # 0.2 mm for a right 14 mm correction): it speaks against the vote only where it rises above
    # what counts as consistent
    if not (ratio <= 1.0 or after <= st.accept_level()):
        return False
    d, a = geometry.pose_error(np.eye(4), vote.fit.C)
    info.update(by="texture", correction_m=float(d), correction_deg=float(np.degrees(a)))
    _trust_corrected(st, s, ref, vote.fit.C, pivot, members, idx, info,
                     f"from {vote.inliers} keypoint matches of {vote.frames} frames")
    return True


def _misfit_after(st: _State, frames: list[int], C: np.ndarray) -> float:
    """The median over frames of each one's median misfit (m) with its neighbours at C @ its pose."""
    m = [np.median(_misfits(st.frames, i, st.cfg.consistency_points, [C @ st.T[i]], st.neighbours(i), st.cfg)[0][0])
         for i in frames]
    m = [x for x in m if np.isfinite(x)]
    return float(np.median(m)) if m else np.inf


def _texture_vote(st: _State, idx: np.ndarray, pivot: np.ndarray):
    """pipelines.texture.segment_vote of up to texture_frames of the frames idx (spread over them), each
    matched with the texture_partners trusted frames nearest it in view; None without keypoints."""
    cfg = st.cfg
    if not cfg.texture or st.keypoints is None or len(idx) == 0:
        return None
    pool = np.flatnonzero(st.trusted)
    pick = idx[np.unique(np.linspace(0, len(idx) - 1, min(cfg.texture_frames, len(idx))).round().astype(int))]
    pairs = [(int(j), int(i)) for j in pick for i in _nearest_in_view(st, pool, st.T[j], cfg.texture_partners)]
    kps = {k: st.keypoints(k) for k in sorted({k for p in pairs for k in p})}
    if all(kps[int(j)] is None for j in pick):
        return None
    length = float(np.median(np.linalg.norm(st.clouds[pick[0]].points, axis=1)))
    return segment_vote(kps, st.T, pairs, pivot, length, cfg)


def _apply_correction(st: _State, s: int, ref: int, C: np.ndarray, pivot: np.ndarray, members: np.ndarray) -> dict:
    """Move segment s's frames by its confirmed correction C (fused about `pivot`, near the boundary);
    returns the model chosen for an unreturned step ({} for any other segment).

    A loss re-solves the tracking frame: the bias is one rigid world transform, C @ T for every frame.
    An unreturned step may be that too (a base station's solution switched), or an error of the
    device's own estimate: its position offset by a fixed vector, its orientation turned about itself
    (the simulator's step, devices/simulator/tracker.py), on top of the bias of the segment before it.
    Then the step's part of C, D (C = that segment's correction at the pivot, then D), turns each frame
    about its own position and moves it by D's move at the pivot, before the earlier segment's
    correction. The two agree near the pivot, where the votes are, and part by D's turn times the
    distance from it (seed 5042: a 0.3 deg step, frames 1.4 m on 9 mm apart): the depth of the frames
    far from it chooses (_step_model)."""
    st.corrections[s] = C
    rigid = {int(i): C @ st.T[i] for i in members}
    prev = _carried_segment(st, s, ref) if s > ref and st.priors.segment_cause(s) == "step" else None
    info = {}
    if prev is not None:
        st.steps[s] = (prev, _twist(geometry.invert(_rigid_at(st, prev, pivot)) @ C, pivot))
        offset = _offset_poses(st, s, members)
        info = _step_model(st, s, rigid, offset)
        if info["step_model"] == "offset":
            rigid = offset
        else:
            del st.steps[s]
    for i, T in rigid.items():
        st.frames.set_pose(i, T)
    return info


def _offset_poses(st: _State, s: int, members: np.ndarray) -> dict:
    """Segment s's frames moved by its correction read as an offset of the device's own pose
    (_apply_correction, st.steps[s] set): frame -> (4, 4)."""
    pri, out = st.priors, {}
    for o in sorted(set(pri.segment[members].tolist())):
        own = members[pri.segment[members] == o]
        # a loss merged into the step's segment (no bias seen at its boundary) re-solved the tracking
        # frame: one rigid bias, the step's correction where that segment begins (seed 5894's segment 2)
        first = own[np.argmax(pri.healthy[own])]
        E = _rigid_at(st, s, st.T[first][:3, 3]) if o != s and pri.segment_cause(o) == "loss" else None
        for i in own:
            out[int(i)] = _corrected(st, s, st.T[i]) if E is None else E @ st.T[i]
    return out


def _step_model(st: _State, s: int, rigid: dict, offset: dict) -> dict:
    """Which reading of a step segment's correction the depth supports: "rigid" (a change of tracking
    frame, the poses `rigid`) unless "offset" (the device's own estimate, the poses `offset`) is clearly
    more consistent on the frames where the two differ by more than the accept level. Those frames are
    compared, at both poses, with the trusted frames that see the most of the same (nearest in position
    and view direction; the trusted frames are outside s, at poses neither reading moves). Clearly: at
    least 4 such frames compared, the offset's median misfit lower on step_model_share of them."""
    cfg = st.cfg
    frames = [i for i in rigid if st.priors.healthy[i] and st.have[i]]
    apart = np.array([np.linalg.norm(rigid[i][:3, 3] - offset[i][:3, 3]) for i in frames])
    far = [frames[k] for k in np.argsort(-apart) if apart[k] > st.accept_level()][:2 * cfg.segment_frames]
    pool = np.setdiff1d(np.flatnonzero(st.trusted), list(rigid))
    lower, ratios = [], []
    for i in far:
        neigh = _nearest_in_view(st, pool, offset[i], cfg.neighbours)
        m, _, _ = _misfits(st.frames, i, cfg.consistency_points, [rigid[i], offset[i]], neigh, cfg)
        ok = np.isfinite(m).all(axis=0)
        if ok.sum() >= cfg.min_neighbours:
            a, b = np.median(m[0][ok]), np.median(m[1][ok])
            lower.append(b < a)
            ratios.append(b / max(a, 1e-12))
    share = float(np.mean(lower)) if lower else 0.0
    model = "offset" if len(lower) >= 4 and share >= cfg.step_model_share else "rigid"
    return {"step_model": model, "step_frames_apart": len(far), "step_frames_compared": len(lower),
            "step_offset_better": share, "step_offset_ratio": float(np.median(ratios)) if ratios else np.nan,
            "step_apart_mm": float(1000 * apart.max()) if len(apart) else 0.0}


def _nearest_in_view(st: _State, pool: np.ndarray, T: np.ndarray, k: int) -> np.ndarray:
    """The k frames of pool whose cameras are nearest the pose T (4, 4): distance (m) plus half a metre
    per unit of 1 - cos of the angle between the optical axes, a cheap stand-in for the shared view."""
    if len(pool) == 0:
        return pool
    d = np.linalg.norm(st.T[pool, :3, 3] - T[:3, 3], axis=1) + 0.5 * (1.0 - st.T[pool, :3, 2] @ T[:3, 2])
    return pool[np.argsort(d, kind="stable")[:k]]


def _rigid_at(st: _State, s: int, point: np.ndarray) -> np.ndarray:
    """Segment s's applied correction (_corrected) at a frame at `point` (3,), as a rigid (4, 4) transform."""
    P = geometry.make_T(np.eye(3), point)
    return _corrected(st, s, P) @ geometry.invert(P)


def _corrected(st: _State, s: int, T: np.ndarray) -> np.ndarray:
    """The pose T (4, 4) of a frame of segment s moved by s's applied correction (_apply_correction)."""
    if s not in st.steps:
        return st.corrections[s] @ T
    prev, x = st.steps[s]
    return _corrected(st, prev, _from_twist(x, T[:3, 3]) @ T)


def _shift_information(H: np.ndarray, pivot_from: np.ndarray, pivot_to: np.ndarray) -> np.ndarray:
    """The information H of a twist about pivot_from, re-expressed about pivot_to."""
    # x_from = A x_to with rotation unchanged and translation t_from = t_to + w x (pivot_to - pivot_from)
    A = np.eye(6)
    d = pivot_to - pivot_from
    A[3:, :3] = np.array([[0, -d[2], d[1]], [d[2], 0, -d[0]], [-d[1], d[0], 0]])
    return A.T @ H @ A


def _bridge(st: _State, i: int) -> np.ndarray | None:
    """Frame i's pose bridged from the trusted frames (pipelines.pose_bridge.bridge_pose)."""
    a = np.flatnonzero(st.trusted)
    if len(a) == 0:
        return None
    P = None if st.priors.flags["invalid"][i] else st.priors.T_world_camera[i]
    return bridge_pose(st.priors.t[a], st.T[a], st.priors.T_world_camera[a], float(st.priors.t[i]), P)


def _decide_suspect(st: _State, i: int) -> bool:
    """Frame i's pose: repaired by ICP, its tracker pose verified, bridged, or left out (with why).
    True when it is left out because no pose ICP found agrees with the trusted frames, or ICP slid
    beyond the prior's doubt (not because its own view leaves a direction free or nothing was there to
    check it against)."""
    cfg, pri = st.cfg, st.priors
    has_prior = not pri.flags["invalid"][i]
    prior = st.T[i].copy() if has_prior else None
    bridge = _bridge(st, i)
    inits = ([prior] if has_prior else []) + ([bridge] if bridge is not None else [])
    C_prev = st.carried.get(int(st.segment[i]))
    if has_prior and C_prev is not None:
        inits.append(C_prev @ prior)      # the neighbouring segment's correction carried over (_carried_correction)
    if has_prior and bridge is not None and pri.flags["frozen"][i]:
        # a held position with the gyro still turning: the tracker's orientation, the bridged position
        inits.append(geometry.make_T(prior[:3, :3], bridge[:3, 3]))
    r = _check_frame(st, i, prior, inits)
    st.notes[int(i)] = {k: (float(v) if isinstance(v, (float, np.floating)) else v) for k, v in r.items()
                        if k in ("improved", "compared", "constraint", "constraint_pairs", "sigma_mm", "fitness",
                                 "share", "share_prior", "icp")}
    st.notes[int(i)].update(misfit_mm=float(1000 * r["cost"]) if np.isfinite(r["cost"]) else None,
                            misfit_prior_mm=float(1000 * r["cost_prior"]) if np.isfinite(r["cost_prior"]) else None)
    why = st.reason[i] or ", ".join(pri.flag_names(i)) or "hinted"
    if r["T"] is None:
        st.status[i], st.reason[i] = "rejected", f"{why}: no trusted frame to check it against"
        return False
    # how far ICP moved from the init it started at (for a hold: the bridged pose, not the stale prior)
    plausible = any(_plausible(r["T"], T0, cfg.max_correction_m, cfg.max_correction_deg)
                    for T0 in inits)
    if has_prior and plausible and _clearly_better(st, r) and not _same_pose(r["T"], prior, cfg):
        st.frames.set_pose(i, _keep_prior_where_weak(st, i, r, prior))
        st.status[i], st.reason[i] = "repaired", f"{why}: ICP clearly more consistent ({r['improved']}/{r['compared']} frames)"
    elif has_prior and st.consistent(r["cost_prior"], r["share_prior"], r["share_ref"]) and _prior_stands(st, i, r, prior):
        st.status[i] = "tracker" if st.status[i] == "pending" and not pri.flag_names(i) else "verified"
        st.reason[i] = f"{why}: tracker pose consistent with {r['neighbours']} trusted frames"
    elif not has_prior and plausible and _constrained(st, r["constraint_pairs"], r["constraint"]) \
            and st.consistent(r["cost"], r["share"], r["share_ref"]) \
            and r["neighbours"] >= cfg.min_neighbours:
        st.frames.set_pose(i, r["T"])
        st.status[i], st.reason[i] = "bridged", f"{why}: no tracker pose; ICP pose constrained and consistent"
    else:
        st.status[i] = "rejected"
        if not _constrained(st, r["constraint_pairs"], r["constraint"]):
            st.reason[i] = (f"{why}: the geometry does not constrain its pose (constraint {r['constraint_pairs']:.4f}, "
                            f"trusted frames {st.constraint_typical:.4f})")
        elif not plausible:
            st.reason[i] = f"{why}: ICP moved it implausibly far"
        else:
            st.reason[i] = f"{why}: no pose consistent with the trusted frames"
        # an ICP pose beyond the prior's doubt says nothing of the frame's own view: its constraint is
        # measured at a wrong overlap (seed 65398: 15 frames slid 9 cm to metres at 1.3-1.8 mm misfit, 6/6 "improved")
        return _constrained(st, r["constraint_pairs"], r["constraint"]) or not plausible
    st.trusted[i] = True
    return False


def _keep_prior_where_weak(st: _State, i: int, r: dict, prior: np.ndarray) -> np.ndarray:
    """The repaired pose of frame i: ICP's, except that a frame flagged only as a jump (whose offset the
    stream removed: a tracker pose within cfg.jump_doubt_m) keeps its prior along the directions ICP
    determines less well than that (_weak_sigma per eigen-direction of the information). Seed 65398:
    jump frames 2-8 with priors 4.1-5.6 mm off were repaired 1.6-22.6 mm off, the move 45-98 % along
    the one direction their trusted neighbours leave free (sigma 7-10 mm, the next 0.7 mm): at the
    true pose the misfit with them was no lower than at the slide."""
    if st.priors.flag_names(i) != ["jump"] or r["count"] <= 6:
        return r["T"]
    sigma, V, S = _direction_sigmas(r["H"], r["rss"], r["count"], r["length"], st.cfg.correlated_points)
    move = V.T @ np.linalg.solve(S, _twist(r["T"] @ geometry.invert(prior), r["pivot"]))
    move[sigma > st.cfg.jump_doubt_m] = 0.0
    return _from_twist(S @ (V @ move), r["pivot"]) @ prior


def _prior_stands(st: _State, i: int, r: dict, prior: np.ndarray) -> bool:
    """May frame i's consistent tracker pose stand? Always for a frame nothing speaks against; for a
    suspect one (hinted by the stream, screened out, in an unconfirmed segment) only where the geometry
    could have seen it wrong (_constrained) and the depth does not speak against it (_contradicted). A
    weakly constrained clutter scene (seed 4279: pair constraint 0.0003) passed a 14 mm switching bias
    as consistent, both as the segment's "no bias" votes and frame by frame."""
    if not st.priors.flag_names(i) and not st.reason[i]:
        return True
    return _constrained(st, r["constraint_prior"]) and not _contradicted(st, r, prior)


def _contradicted(st: _State, r: dict, prior: np.ndarray) -> bool:
    """Does the depth speak against a hinted tracker pose? ICP found another pose (beyond bias_min_m /
    bias_min_deg) at a misfit clearly below the prior's (improve_ratio), though not clearly better with
    enough neighbours to be applied. On real depth the trusted frames' own misfit is millimetres, so
    "consistent" lets poses centimetres off along the surfaces pass (real slice: a held frame 31.6 mm
    off at 8.8 mm misfit where ICP reached 3.1 mm); such a pose is neither verified nor a vote against
    a bias."""
    return bool(r["T"] is not None and np.isfinite(r["cost"]) and np.isfinite(r["cost_prior"])
                and r["cost"] <= st.cfg.improve_ratio * r["cost_prior"] and not _same_pose(r["T"], prior, st.cfg))


def _same_pose(A: np.ndarray, B: np.ndarray, cfg: RegistrationConfig) -> bool:
    d, a = geometry.pose_error(A, B)
    return bool(d < cfg.bias_min_m and np.degrees(a) < cfg.bias_min_deg)


def _repair_suspects(st: _State, progress=None) -> None:
    """Every frame not trusted yet, nearest the trusted frames in time first (each accepted frame is a
    neighbour for the next: across a long hold the next frame in starts from its checked neighbour).

    A segment whose bias the depth could not confirm shares one unknown bias over all its frames: once
    cfg.give_up_after of them, the nearest the trusted frames, found no pose consistent with the same
    trusted neighbours, its further frames with those neighbours (further from them in time, seeing
    less of what they saw) are left out unchecked. Frames left out as unconstrained do not count: that
    is their own view (a plane), and a later frame of the segment that sees more may be repaired;
    unless ICP slid beyond the prior's doubt (max_correction_m / _deg from every init): then the
    neighbours admit far poses at a low misfit, and a later frame that slides less passes (seed
    65398: 15 frames slid 9 cm to metres, the 16th slid 57 mm and was repaired 47 mm off, 11 more against
    it up to 46 mm off; seeds 1125 and 1186 lose 15 and 5 frames repaired 2-7 and 11-17 mm off).
    Each check costs a model, ICP from 3-4 inits and the misfits: the 160-frame bench
    session's two unconfirmed segments (93 frames, 78 left out) were most of its registration time and
    what made it grow faster than the frames."""
    todo = [int(i) for i in np.flatnonzero(~st.trusted & st.have)]
    n = len(todo)
    failed: dict[tuple, int] = {}     # (unconfirmed segment, its trusted neighbours) -> frames left out
    while todo:
        a = np.flatnonzero(st.trusted)
        if len(a) == 0:
            break
        gap = [np.min(np.abs(st.priors.t[a] - st.priors.t[j])) for j in todo]
        i = todo.pop(int(np.argmin(gap)))
        key = (int(st.segment[i]), tuple(sorted(st.neighbours(i).tolist()))) \
            if int(st.segment[i]) in st.unconfirmed else None
        if key is not None and 0 < st.cfg.give_up_after <= failed.get(key, 0):
            st.status[i] = "rejected"
            why = st.reason[i] or ", ".join(st.priors.flag_names(i)) or "hinted"
            st.reason[i] = (f"{why}: not checked: {failed[key]} frames of its segment nearer the same trusted "
                            "frames had no pose consistent with them")
        elif _decide_suspect(st, i) and key is not None:
            failed[key] = failed.get(key, 0) + 1
        if progress:
            progress("verifying", n - len(todo), n)
    for i in todo:
        st.status[i], st.reason[i] = "rejected", "no trusted frame to check it against"


def _loo_check(st: _State, progress=None) -> list[dict]:
    """Leave-one-out ICP of trusted frames: what ICP would change where the tracker is trusted; with
    refine_healthy the ICP poses are applied (sources without a tracker: TUM, Redwood)."""
    cfg = st.cfg
    checks: list[dict] = []
    n_check = len(st.status) if cfg.refine_healthy else cfg.check_frames
    cand = np.flatnonzero(st.trusted & st.have)
    if n_check <= 0 or len(cand) < 2:
        return checks
    pick = cand[np.unique(np.linspace(0, len(cand) - 1, min(n_check, len(cand))).round().astype(int))]
    T_fixed = st.T.copy()
    for i in pick:
        others = cand[cand != i]
        others = others[np.argsort(np.abs(others - i))][:20]
        loo = _Model(cfg)
        for j in others:
            loo.add(st.clouds[j], T_fixed[j])
        Tc, fit, rmse = icp(_source_levels(st.clouds[i], cfg), loo.levels(), T_fixed[i], cfg)
        dT = Tc @ geometry.invert(T_fixed[i])
        dd, da = geometry.pose_error(np.eye(4), dT)
        ok = fit >= cfg.min_fitness and _plausible(Tc, T_fixed[i], cfg.max_correction_m, cfg.max_correction_deg)
        checks.append({"frame": int(i), "icp_change_mm": float(1000 * dd), "icp_change_deg": float(np.degrees(da)),
                       "fitness": float(fit), "rmse_mm": float(1000 * rmse), "plausible": bool(ok)})
        if cfg.refine_healthy and ok:
            st.frames.set_pose(i, Tc)
            st.status[i] = "icp"
        if progress:
            progress("icp check", len(checks), len(pick))
    return checks


def _check_drift(st: _State) -> list[dict]:
    """Stretches of trusted frames posed by one estimate checked only near their start (a corrected
    segment, the frames of a step or a jump whose offset the stream removed), each checked for a slow
    drift against the trusted frames outside every stretch (pipelines.stretch_drift)."""
    cfg = st.cfg
    if cfg.drift_frames <= 0:
        return []
    # every trusted frame of a corrected segment: its repaired frames were registered to its own frames
    moved = [s for s, C in st.corrections.items() if not np.allclose(C, np.eye(4))] + list(st.steps)
    eligible = st.have & (np.isin(st.segment, moved) | (st.priors.flags["jump"] & np.isin(st.status, ANCHORS)))
    # checked against frames no stretch's estimate moved: another corrected segment may carry its own
    # drift (seed 18275: segment 2 checked against segment 1's last frames, 4-5 mm off, moved 4 mm worse)
    pool = np.array([i for i in np.flatnonzero(st.trusted & ~eligible) if st.status[i] in ANCHORS], int)
    runs = stretches(eligible, st.trusted, st.segment, cfg.segment_frames)
    return [_drift_stretch(st, r, pool) for r in runs] if len(pool) else []


def _drift_votes(st: _State, far: np.ndarray, pool: np.ndarray, P: np.ndarray, length: float) -> list[dict]:
    """ICP of each frame of far to the frames of pool nearest it in view: its correction as a twist about
    P with its information (check_weight), where ICP's pose is plausible and consistent with them."""
    cfg, out = st.cfg, []
    for i in far:
        neigh = _nearest_in_view(st, pool, st.T[i], cfg.neighbours)
        r = _check_frame(st, i, None, [st.T[i]], neigh)
        if r["T"] is None or r.get("count", 0) <= 6 or r["neighbours"] < cfg.min_neighbours \
                or not st.consistent(r["cost"], r["share"], r["share_ref"]) \
                or not _plausible(r["T"], st.T[i], cfg.max_correction_m, cfg.max_correction_deg):
            continue
        s2 = r["rss"] / r["count"] * cfg.correlated_points
        out.append({"frame": int(i), "neigh": neigh, "x": _twist(r["T"] @ geometry.invert(st.T[i]), P),
                    "W": check_weight(r["H"], s2, r["pivot"], P, length, cfg.drift_sigma_m)})
    return out


def _drift_stretch(st: _State, members: np.ndarray, pool: np.ndarray) -> dict:
    """One stretch's drift check: fitted, and applied to all its frames when significant, larger than
    the tracker's noise (bias_min_m) on some checked frame and cutting the misfits of the checked frames
    it moves by more than half that with their outside neighbours (as a segment's pooled gain)."""
    cfg = st.cfg
    P = st.T[members[0], :3, 3].copy()
    t = st.priors.t[members]
    tau = (t - t[0]) / max(float(t[-1] - t[0]), 1e-9)
    far = spread(members, cfg.drift_frames)
    length = float(np.median([np.median(np.linalg.norm(st.clouds[i].points, axis=1)) for i in far]))
    info = {"frames": [int(members[0]), int(members[-1])], "segment": int(st.segment[members[0]]),
            "duration_s": float(t[-1] - t[0]), "pool": int(len(pool)), "applied": False}
    votes = _drift_votes(st, far, pool, P, length)
    info["checked"] = len(votes)
    if len(votes) < 2 * cfg.min_neighbours:
        info["why"] = "too few frames registered to frames outside the stretch"
        return info
    k = np.searchsorted(members, [v["frame"] for v in votes])
    fit = fit_drift(np.array([v["x"] for v in votes]), np.array([v["W"] for v in votes]), tau[k], length,
                    cfg.jump_doubt_m, cfg.drift_alpha)
    x = moves(fit["theta"], tau[k])
    size = move_sizes(x, P, st.T[members[k], :3, 3])
    info.update(chi2=fit["chi2"], chi2_level=fit["chi2_level"], max_move_mm=float(1000 * size.max()))
    if not fit["significant"] or size.max() < cfg.bias_min_m:
        info["why"] = "no drift beyond the checks' uncertainty and the tracker's noise"
        return info
    ratios = []
    for v, xi, sz in zip(votes, x, size):
        if sz >= 0.5 * cfg.bias_min_m:
            i = v["frame"]
            c, _, _ = _misfits(st.frames, i, cfg.consistency_points, [st.T[i], _from_twist(xi, P) @ st.T[i]], v["neigh"], cfg)
            ok = np.isfinite(c).all(axis=0)
            if ok.any():
                ratios.append(np.median(c[1][ok]) / max(np.median(c[0][ok]), 1e-12))
    better = float(np.mean(np.array(ratios) < 1.0)) if ratios else 0.0
    ratio = float(np.median(ratios)) if ratios else np.inf
    info.update(gain_frames=len(ratios), gain_better=better, gain_ratio=ratio)
    if len(ratios) < cfg.min_neighbours or better < 0.6 or ratio > cfg.pooled_ratio:
        info["why"] = f"no clear gain ({better:.2f} of {len(ratios)} frames better, median ratio {ratio:.2f})"
        return info
    for i, xi in zip(members, moves(fit["theta"], tau)):
        st.frames.set_pose(int(i), _from_twist(xi, P) @ st.T[i])
        st.reason[i] = (st.reason[i] + "; " if st.reason[i] else "") + \
            f"drift along its stretch corrected ({info['max_move_mm']:.1f} mm at most on the checked frames)"
    info["applied"] = True
    return info


def _segment0_anchor(st: _State, ref: int, segments: list[dict]) -> tuple[np.ndarray | None, str]:
    """The transform (4, 4) moving a map built in segment ref's tracking frame into segment 0's, and how
    it was found (pipelines.map_anchor): the repair of segment 0's single healthy frame, or, where that
    frame was left out, its ICP against the trusted frames when it clearly improves their consistency
    (weak_anchor: along the directions it holds at all; reported in segment 0's entry). None: no move."""
    pri, cfg = st.priors, st.cfg
    healthy = pri.healthy & st.have
    A = first_segment_anchor(st.T, pri.T_world_camera, st.status, st.segment, healthy, ref)
    first = np.flatnonzero(healthy & (st.segment == 0))
    if A is not None or ref == 0 or len(first) != 1 or st.status[first[0]] != "rejected":
        return A, "its repaired frame"
    k = int(first[0])
    bridge = _bridge(st, k)
    r = _check_frame(st, k, st.T[k], [st.T[k]] + ([bridge] if bridge is not None else []))
    if r["T"] is None or "H" not in r or not _improves(st, r) or _same_pose(r["T"], st.T[k], cfg) \
            or not _plausible(r["T"], st.T[k], cfg.max_correction_m, cfg.max_correction_deg):
        return None, ""
    A, info = weak_anchor(r["T"], pri.T_world_camera[k], r["H"], r["count"], r["length"], r["pivot"],
                          cfg.constraint_floor)
    info.update(anchor_frame=k, anchor_improved=r["improved"], anchor_compared=r["compared"],
                anchor_misfit_mm=1000 * r["cost"], anchor_misfit_prior_mm=1000 * r["cost_prior"])
    for x in segments:
        if x["segment"] == 0:
            x.update(info)
    return A, f"its frame {k}'s ICP in {info['anchor_directions']} of 6 directions"


def _tracker_only(priors, have: np.ndarray) -> RegistrationResult:
    m = len(priors.t)
    used = have & ~priors.flags["invalid"] & ~priors.flags["frozen"]
    status = ["tracker" if u else "rejected" for u in used]
    return RegistrationResult(priors.T_world_camera.copy(), used, status, np.zeros(m), np.zeros(m),
                              np.full(m, np.nan))


def register(priors, clouds: list[FrameCloud | None], cfg: RegistrationConfig, progress=None,
             keypoints=None) -> RegistrationResult:
    """Check the prior poses (pipelines.poses.PriorPoses) against the depth of frame clouds (None =
    unreadable frame): keep, repair or leave out each frame (see the module docstring). keypoints:
    frame -> pipelines.texture.Keypoints or None (a LazyKeypoints), for the texture vote; None: no vote."""
    m = len(priors.t)
    have = np.array([c is not None and len(c.points) >= 50 for c in clouds])
    if not cfg.enabled:
        return _tracker_only(priors, have)
    st = _State(priors, clouds, cfg, have, _WorldFrames(clouds, priors.T_world_camera.copy(), cfg),
                np.zeros(m, bool), ["pending"] * m, [""] * m, np.full(m, np.nan), keypoints=keypoints)
    merged = _merge_boundaries(st)
    ref = _map_frame(st)
    seg_ids = sorted(set(st.segment.tolist()) - {ref}, key=lambda s: abs(s - ref))
    segments = merged
    for k, s in enumerate(seg_ids):
        segments.append(_confirm_segment(st, s, ref))
        if progress:
            progress("segments", k + 1, len(seg_ids))
    _repair_suspects(st, progress)
    drift = _check_drift(st)
    checks = _loo_check(st, progress)
    if not st.trusted.any():
        raise ScanmapError(f"no frame of {m} has a pose the depth can verify")
    used = np.array([have[i] and st.status[i] not in ("rejected", "pending") for i in range(m)])
    A, how = _segment0_anchor(st, ref, segments)
    T = st.T if A is None else A @ st.T     # segment 0's tracking frame is the map frame (pipelines.map_anchor)
    if A is not None:
        d0, a0 = geometry.pose_error(np.eye(4), A)
        warn(f"the map is built in segment {ref}'s tracking frame and moved into segment 0's by {how} "
             f"({1000 * d0:.1f} mm, {np.degrees(a0):.2f} deg)")
    d, a = geometry.pose_error(priors.T_world_camera, T)
    decisions = [{"frame": int(i), "status": st.status[i], "reason": st.reason[i] or ", ".join(priors.flag_names(i)),
                  "correction_mm": float(1000 * d[i]), "correction_deg": float(np.degrees(a[i])),
                  **st.notes.get(int(i), {})}
                 for i in range(m) if st.status[i] != "tracker" or not have[i]]
    return RegistrationResult(T, used, st.status, d, np.degrees(a), st.fitness, segments, checks, decisions, drift)
