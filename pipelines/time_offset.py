"""The camera-to-tracker time offset, estimated from the data.

Convention: a frame stamped t was taken at tracker time t + offset (the simulator's `--latency-ms L`
stamps frames L after their exposure: offset = -L).

Method: consecutive healthy frames (gaps of 1 and 2 frames) are registered to each other (point-to-plane
ICP, Open3D), which measures the camera's relative rotation without the tracker's clock. The tracker's
relative rotation between the frame times shifted by a candidate offset must match it; the offset is the
minimum of the summed squared rotation residuals over a grid of +-search_s (2 ms steps, then refined
to 0.1 ms), with pairs whose residual is far beyond the median dropped (ICP failures). Its uncertainty
is the Gauss-Newton one: sigma^2 = s^2 / sum |d r / d offset|^2. Only changes of the angular velocity
reveal an offset (a constant turn gives the same relative rotations at any shift): when the motion
does not, the offset stays 0 with a warning.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from scanmap import geometry
from scanmap.config import Config
from scanmap.errors import warn


@dataclass
class TimeOffset:
    offset_s: float = 0.0              # applied offset
    sigma_s: float | None = None       # its standard uncertainty (None: not estimated)
    estimate_s: float | None = None    # the estimate, applied or not
    pairs: int = 0
    status: str = "not estimated"
    notes: list[str] = field(default_factory=list)

    def report_fields(self) -> dict:
        """What report.json carries: time_offset_s, time_offset_sigma_s and the whole estimate."""
        return {"time_offset_s": self.offset_s, "time_offset_sigma_s": self.sigma_s, "time_offset": self.to_dict()}

    def to_dict(self) -> dict:
        return {"time_offset_s": self.offset_s, "time_offset_sigma_s": self.sigma_s, "estimate_s": self.estimate_s,
                "pairs": self.pairs, "status": self.status, "notes": self.notes}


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


def measured_rotations(clouds, T_world_camera: np.ndarray, pairs: list[tuple[int, int]], reg_cfg):
    """Relative camera rotations R_ci_cj (k, 3, 3) of frame pairs registered to each other (ICP from the
    tracker's relative pose), which pairs registered (k,) bool and the rotations' information (k, 3, 3)
    (_rotation_information)."""
    from .registration import _o3d_cloud, icp

    R = np.tile(np.eye(3), (len(pairs), 1, 1))
    W = np.zeros((len(pairs), 3, 3))
    ok = np.zeros(len(pairs), bool)
    for k, (i, j) in enumerate(pairs):
        tgt = _o3d_cloud(clouds[i].points, clouds[i].normals)
        levels = [tgt.voxel_down_sample(v) if v > reg_cfg.voxels[-1] else tgt for v in reg_cfg.voxels]
        init = geometry.invert(T_world_camera[i]) @ T_world_camera[j]
        T_ij, fit, _ = icp(_o3d_cloud(clouds[j].points, clouds[j].normals), levels, init, reg_cfg)
        d, a = geometry.pose_error(init, T_ij)
        # a registration that lost the scene, or moved far from the tracker's guess, measures nothing
        ok[k] = fit >= reg_cfg.min_fitness and d < 0.1 and np.degrees(a) < 5.0
        R[k] = T_ij[:3, :3]
        if ok[k]:
            W[k] = _rotation_information(clouds, i, j, T_ij, reg_cfg)
    return R, ok, W


def _residuals(stream, t_i, t_j, R_tc: np.ndarray, R_meas: np.ndarray, offset: float) -> np.ndarray:
    """(k, 3) rotation vectors of R_pred^T R_meas with the tracker sampled at t + offset."""
    Ti, vi = stream.at(t_i + offset)
    Tj, vj = stream.at(t_j + offset)
    Ri, Rj = Ti[:, :3, :3] @ R_tc, Tj[:, :3, :3] @ R_tc
    R_pred = np.swapaxes(Ri, 1, 2) @ Rj
    r = Rotation.from_matrix(np.swapaxes(R_pred, 1, 2) @ R_meas).as_rotvec()
    r[~(vi & vj)] = np.nan
    return r


def _weighted(r: np.ndarray, L: np.ndarray) -> np.ndarray:
    """(k, 3) residuals whitened by L (k, 3, 3) (W = L^T L): |out|^2 = r^T W r."""
    return np.einsum("kij,kj->ki", L, r)


def fit_offset(stream, t_i, t_j, R_tc, R_meas, search_s: float = 0.1, W: np.ndarray | None = None):
    """Offset (s), sigma (s) and the pairs kept, matching measured relative rotations R_meas (k, 3, 3)
    of frames stamped t_i, t_j (k,) to the tracker stream's, residuals weighted by W (k, 3, 3) (the
    measurements' information; None = equal). sigma is inf when the motion cannot tell."""
    keep = np.ones(len(t_i), bool)
    if W is None:
        L = np.tile(np.eye(3), (len(t_i), 1, 1))
    else:       # normalised so the typical pair weighs 1: sigma keeps its meaning from the scatter
        Wn = W / max(float(np.median(np.trace(W, axis1=1, axis2=2))) / 3, 1e-12)
        vals, vecs = np.linalg.eigh(Wn)
        L = np.swapaxes(vecs * np.sqrt(np.clip(vals, 0, None))[:, None, :], 1, 2)

    def res(sel, o):
        return _weighted(_residuals(stream, t_i[sel], t_j[sel], R_tc, R_meas[sel], o), L[sel])

    def cost(o, keep):
        return float(np.nansum(res(keep, o) ** 2))

    grid = np.arange(-search_s, search_s + 1e-9, 0.002)
    best = 0.0
    for _ in range(3):          # fit, drop the pairs far off, fit again
        c = np.array([cost(o, keep) for o in grid])
        best = float(grid[int(np.argmin(c))])
        fine = best + np.arange(-0.0025, 0.0025 + 1e-9, 0.0001)
        best = float(fine[int(np.argmin([cost(o, keep) for o in fine]))])
        r = np.linalg.norm(res(np.ones(len(t_i), bool), best), axis=1)
        med = np.nanmedian(r[keep])
        new = np.isfinite(r) & (r <= max(4.0 * med, np.radians(0.05)))
        if (new == keep).all():
            break
        keep = new
    h = 0.002
    r0 = res(keep, best)
    g = (res(keep, best + h) - res(keep, best - h)) / (2 * h)
    fin = np.all(np.isfinite(r0), axis=1) & np.all(np.isfinite(g), axis=1)
    dof = max(3 * int(fin.sum()) - 1, 1)
    s2 = float(np.sum(r0[fin] ** 2)) / dof
    info = float(np.sum(g[fin] ** 2))
    sigma = float(np.sqrt(s2 / info)) if info > 0 else np.inf
    if abs(best) >= search_s - 0.002:
        sigma = np.inf           # at the edge of the search: no minimum inside
    return best, sigma, keep


def estimate_time_offset(session, priors, clouds, cfg: Config) -> TimeOffset:
    """Estimate the offset from healthy frame pairs of `session` (priors: pipelines.poses.PriorPoses at
    offset 0; clouds: the registration clouds)."""
    pc = cfg.poses
    have = np.array([c is not None and len(c.points) >= 50 for c in clouds])
    ok = priors.healthy & have
    pairs = [(i, i + k) for k in (1, 2) for i in range(len(ok) - k)
             if ok[i] and ok[i + k] and priors.segment[i] == priors.segment[i + k]]
    if len(pairs) > pc.time_offset_pairs:
        pairs = [pairs[int(q)] for q in np.linspace(0, len(pairs) - 1, pc.time_offset_pairs).round()]
    out = TimeOffset()
    if len(pairs) < 5:
        out.status = "too few healthy frame pairs"
        return out
    R_meas, reg_ok, W = measured_rotations(clouds, priors.T_world_camera, pairs, cfg.registration)
    p = np.array(pairs)[reg_ok]
    if len(p) < 5:
        out.status = "too few frame pairs registered"
        return out
    t = priors.t
    R_tc = session.T_tracker_camera[:3, :3]
    est, sigma, keep = fit_offset(session.poses, t[p[:, 0]], t[p[:, 1]], R_tc, R_meas[reg_ok], pc.time_offset_search_s,
                                  W[reg_ok] if pc.time_offset_weighted else None)
    out.estimate_s, out.sigma_s, out.pairs = est, (sigma if np.isfinite(sigma) else None), int(keep.sum())
    if not np.isfinite(sigma) or sigma > pc.time_offset_max_sigma_s:
        out.status = "not observable"
        out.notes.append("the motion does not reveal the camera-tracker time offset (too little change of "
                         "rotation between frames); it stays 0")
        return out
    if abs(est) >= max(3 * sigma, pc.time_offset_min_s):
        out.offset_s, out.status = est, "estimated, applied"
    else:
        out.status = "estimated, not significant"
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
