"""Registration: trust the healthy tracker, use ICP to detect and repair its faults.

A healthy Lighthouse pose (sub-millimetre jitter) beats point-to-plane ICP on ToF depth (millimetres
of noise), so healthy frames keep their tracker pose. ICP (Open3D, point-to-plane, coarse to fine,
robust kernel) is used where the tracker is known to be wrong:

- switching bias: each segment after a loss of tracking is fused into a submap and registered to the
  map of the segments before it; the one rigid correction is applied to every frame of the segment
  (small corrections are noise and are not applied, implausible ones are rejected);
- frozen / invalid stretches: frames are bridged by interpolating the neighbouring good poses, then
  registered to the map of the healthy frames;
- jumps: the offset measured from the stream (pipelines.poses) is checked by ICP; if ICP disagrees
  by more than the repair's expected error, the ICP pose is used.
A correction is rejected (the frame is not fused) when the fit is poor or the correction is larger
than the prior's doubt allows.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from scanmap import geometry
from scanmap.config import RegistrationConfig
from scanmap.errors import warn

from .fusion import VoxelFusion, project_to_surface


@dataclass
class FrameCloud:
    """A frame's cloud downsampled for registration: points (n, 3), normals (n, 3) in the camera frame."""

    points: np.ndarray
    normals: np.ndarray


@dataclass
class RegistrationResult:
    T_world_camera: np.ndarray               # (m, 4, 4) final poses
    used: np.ndarray                          # (m,) bool: frames to fuse and export
    status: list[str]                         # per frame: tracker | segment | bridged | jump-kept | jump-icp | rejected
    correction_m: np.ndarray                  # (m,) |final - prior| translation
    correction_deg: np.ndarray                # (m,)
    fitness: np.ndarray                       # (m,) ICP fitness where ICP ran, nan elsewhere
    segments: list[dict] = field(default_factory=list)
    checks: list[dict] = field(default_factory=list)   # leave-one-out ICP of healthy frames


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


def icp(source, target_levels, init: np.ndarray, cfg: RegistrationConfig):
    """Coarse-to-fine point-to-plane ICP of an Open3D cloud `source` (with normals) to pre-downsampled
    targets (one per cfg.voxels level). Returns (T (4,4), fitness, inlier_rmse) of the finest level."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    T = np.asarray(init, dtype=np.float64).copy()
    fitness, rmse = 0.0, np.inf
    for voxel, iters, target in zip(cfg.voxels, cfg.max_iterations, target_levels):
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


class _Model:
    """The registration target: healthy frames fused at the finest ICP voxel, downsampled per level."""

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
                m = project_to_surface(m, k=24)
            pc = _o3d_cloud(m.points, m.normals)
            self._levels = [pc.voxel_down_sample(v) if v > self.cfg.voxels[-1] else pc for v in self.cfg.voxels]
            for lv in self._levels:
                nn = np.asarray(lv.normals)
                nn /= np.maximum(np.linalg.norm(nn, axis=1, keepdims=True), 1e-12)
                lv.normals = __import__("open3d").utility.Vector3dVector(nn)
        return self._levels

    def __len__(self) -> int:
        return self.fusion.n_voxels


def _plausible(dT: np.ndarray, max_m: float, max_deg: float) -> bool:
    d, a = geometry.pose_error(np.eye(4), dT)
    return bool(d <= max_m and np.degrees(a) <= max_deg)


def register(priors, clouds: list[FrameCloud | None], cfg: RegistrationConfig, progress=None) -> RegistrationResult:
    """Refine prior poses (pipelines.poses.PriorPoses) using frame clouds (None = unreadable frame)."""
    m = len(priors.t)
    T_prior = priors.T_world_camera
    T = T_prior.copy()
    have = np.array([c is not None and len(c.points) >= 50 for c in clouds])
    healthy = priors.healthy & have
    status = ["tracker" if healthy[i] else "pending" for i in range(m)]
    fitness = np.full(m, np.nan)
    segments_info: list[dict] = []
    if not cfg.enabled:
        used = have & ~priors.flags["invalid"] & ~priors.flags["frozen"]
        status = ["tracker" if u else "rejected" for u in used]
        d, a = np.zeros(m), np.zeros(m)
        return RegistrationResult(T, used, status, d, a, fitness, segments_info)

    seg = priors.segment
    seg_ids = sorted(set(seg.tolist()))
    counts = {s: int((healthy & (seg == s)).sum()) for s in seg_ids}
    ref = 0 if counts.get(0, 0) >= 3 else max(counts, key=counts.get)
    if ref != 0:
        warn(f"too few healthy frames before the first loss of tracking; segment {ref} is the map frame")
    model = _Model(cfg)
    for i in np.flatnonzero(healthy & (seg == ref)):
        model.add(clouds[i], T[i])
    good = healthy & (seg == ref)

    # 1. one rigid correction per later segment (switching bias), nearest segments first
    order = sorted((s for s in seg_ids if s != ref), key=lambda s: abs(s - ref))
    for s in order:
        members = np.flatnonzero(seg == s)
        idx = np.flatnonzero(healthy & (seg == s))
        info = {"segment": int(s), "frames": int(len(members)), "healthy": int(len(idx))}
        if len(idx) == 0 or len(model) == 0:
            info["status"] = "no healthy frames"
            segments_info.append(info)
            continue
        # the frames of the segment nearest the loss overlap the map most: each is registered alone
        # (a multi-frame submap drags in frames that see new ground) and their corrections, which
        # are one and the same bias, are averaged
        near = idx[np.argsort(np.abs(idx - (members[0] if s > ref else members[-1])))][:cfg.segment_frames]
        Cs, fits, rmses = [], [], []
        for i in near:
            Ti, fit_i, rmse_i = icp(_o3d_cloud(clouds[i].points, clouds[i].normals), model.levels(), T[i], cfg)
            Ci = Ti @ geometry.invert(T[i])
            fitness[i] = fit_i
            if fit_i >= cfg.min_fitness and _plausible(Ci, cfg.max_correction_m, cfg.max_correction_deg):
                Cs.append(Ci)
                fits.append(fit_i)
                rmses.append(rmse_i)
        if Cs:
            C = geometry.average_poses(np.array(Cs), np.array(fits))
            fit, rmse = float(np.mean(fits)), float(np.mean(rmses))
            spread = geometry.pose_error(np.array(Cs), np.repeat(C[None], len(Cs), axis=0))[0]
            info["spread_mm"] = float(1000 * np.median(spread))
        else:
            C, fit, rmse = np.eye(4), 0.0, float("inf")
        info["frames_registered"] = len(Cs)
        d, a = geometry.pose_error(np.eye(4), C)
        info.update(fitness=fit, rmse_m=rmse, correction_m=float(d), correction_deg=float(np.degrees(a)))
        if not Cs:
            info["status"] = "rejected"
            warn(f"segment {s}: bias correction {1000 * d:.1f} mm / {np.degrees(a):.2f} deg (fitness {fit:.2f}) "
                 "rejected; its frames are not fused")
            healthy[members] = False
            for i in members:
                status[i] = "rejected"
        else:
            if d < cfg.bias_min_m and np.degrees(a) < cfg.bias_min_deg:
                info["status"] = "no bias"
                C = np.eye(4)
            else:
                info["status"] = "corrected"
            T[members] = C @ T[members]
            for i in idx:
                status[i] = "segment" if info["status"] == "corrected" else "tracker"
                model.add(clouds[i], T[i])
            good |= healthy & (seg == s)
        segments_info.append(info)
        if progress:
            progress("segments", len(segments_info), len(order))

    # 2. bridge the faulty frames: interpolate the good neighbours, then ICP against the healthy map.
    #    Nearest the good frames first, and every bridged frame becomes a neighbour for the next: a
    #    hand-held camera curves away from the straight line across a loss of a second or more, and
    #    the next frame in starts from its bridged neighbour instead of from that line.
    todo = [i for i in np.flatnonzero(~good & have) if status[i] != "rejected"]
    anchors = good.copy()
    for k in range(len(todo)):
        ai = np.flatnonzero(anchors)
        if len(ai) == 0:
            for i in todo:
                status[i] = "rejected"
            break
        gap = [np.min(np.abs(priors.t[ai] - priors.t[j])) for j in todo]
        i = todo.pop(int(np.argmin(gap)))
        repaired_jump = priors.flags["jump"][i] and not (priors.flags["invalid"][i] or priors.flags["frozen"][i])
        if repaired_jump:
            init = T[i]
        else:
            init = geometry.interpolate_poses(priors.t[ai], T[ai], priors.t[i:i + 1])[0]
        src = _o3d_cloud(clouds[i].points, clouds[i].normals)
        Tc, fit, rmse = icp(src, model.levels(), init, cfg)
        fitness[i] = fit
        delta = Tc @ geometry.invert(init)
        if fit < cfg.min_fitness or not _plausible(delta, cfg.max_correction_m, cfg.max_correction_deg):
            if repaired_jump:
                status[i] = "jump-kept"  # the stream repair stands; ICP could not check it
                anchors[i] = True
            else:
                status[i] = "rejected"
            continue
        if repaired_jump and _plausible(delta, cfg.jump_verify_m, cfg.jump_verify_deg):
            status[i] = "jump-kept"
        else:
            T[i] = Tc
            status[i] = "jump-icp" if repaired_jump else "bridged"
        anchors[i] = True
        if progress:
            progress("bridging", k + 1, k + 1 + len(todo))

    # 3. leave-one-out ICP check of healthy frames (what ICP would change where the tracker is trusted);
    #    with refine_healthy the ICP poses are applied (sources without a tracker: TUM, Redwood)
    checks: list[dict] = []
    n_check = m if cfg.refine_healthy else cfg.check_frames
    cand = np.flatnonzero(good & have)
    if n_check > 0 and len(cand) >= 2:
        pick = cand[np.unique(np.linspace(0, len(cand) - 1, min(n_check, len(cand))).round().astype(int))]
        T_fixed = T.copy()
        for i in pick:
            others = cand[cand != i]
            others = others[np.argsort(np.abs(others - i))][:20]
            loo = _Model(cfg)
            for j in others:
                loo.add(clouds[j], T_fixed[j])
            src = _o3d_cloud(clouds[i].points, clouds[i].normals)
            Tc, fit, rmse = icp(src, loo.levels(), T_fixed[i], cfg)
            dT = Tc @ geometry.invert(T_fixed[i])
            dd, da = geometry.pose_error(np.eye(4), dT)
            ok = fit >= cfg.min_fitness and _plausible(dT, cfg.max_correction_m, cfg.max_correction_deg)
            checks.append({"frame": int(i), "icp_change_mm": float(1000 * dd), "icp_change_deg": float(np.degrees(da)),
                           "fitness": float(fit), "rmse_mm": float(1000 * rmse), "plausible": bool(ok)})
            if cfg.refine_healthy and ok:
                T[i] = Tc
                status[i] = "icp"
            if progress:
                progress("icp check", len(checks), len(pick))

    used = np.array([have[i] and status[i] != "rejected" and status[i] != "pending" for i in range(m)])
    d, a = geometry.pose_error(T_prior, T)
    res = RegistrationResult(T, used, status, d, np.degrees(a), fitness, segments_info)
    res.checks = checks
    return res
