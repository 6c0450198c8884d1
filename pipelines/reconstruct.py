"""The reconstruction: a Session in, a fused map, obstacles, exports and a report out.

Stages (each in its own module, each with its config section): poses -> clouds -> registration ->
fusion -> obstacles -> export -> report. The pipeline receives an opened Session and never opens
devices. Frames are read twice (once for registration at a coarse resolution, once for fusion with
the final poses) so memory stays bounded by the map, not by the recording.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from scanmap import geometry
from scanmap.config import Config, config_to_dict
from scanmap.errors import ScanmapError, warn

from . import clouds as clouds_mod
from .fusion import VoxelFusion, denoise, voxel_keys

Progress = Callable[[str, int, int], None]


@dataclass
class ReconstructionResult:
    out: Path
    report: dict
    files: dict[str, str] = field(default_factory=dict)


def downsample(points: np.ndarray, normals: np.ndarray, voxel: float):
    """Voxel means of points (n, 3) and normals (n, 3) (numpy, one np.unique)."""
    if len(points) == 0:
        return points, normals
    keys = voxel_keys(points, voxel)
    uk, inv, cnt = np.unique(keys, return_inverse=True, return_counts=True)
    m = len(uk)
    p = np.stack([np.bincount(inv, points[:, i], m) for i in range(3)], axis=1) / cnt[:, None]
    n = np.stack([np.bincount(inv, normals[:, i], m) for i in range(3)], axis=1)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    return p, n


def _readable_frames(session, records, indices, prog: Progress, stage: str):
    """(index, Frame) of records[indices] that load, reporting progress per frame; a frame that does
    not load is skipped here (the first pass over the frames already warned about it)."""
    for j, k in enumerate(indices):
        try:
            fr = session.load_frame(records[k])
        except ScanmapError:
            continue
        yield k, fr
        prog(stage, j + 1, len(indices))


def write_tum(path: Path, t: np.ndarray, T_map_camera: np.ndarray) -> None:
    """camera_poses.txt: one line `t tx ty tz qx qy qz qw` per pose (camera to map)."""
    p, q = geometry.pose7_from_T(T_map_camera)
    lines = ["# t tx ty tz qx qy qz qw (camera to map)"]
    lines += [f"{ti:.6f} {x[0]:.6f} {x[1]:.6f} {x[2]:.6f} {r[0]:.8f} {r[1]:.8f} {r[2]:.8f} {r[3]:.8f}"
              for ti, x, r in zip(t, p, q)]
    path.write_text("\n".join(lines) + "\n")


def reconstruct(session, cfg: Config, out: str | Path, progress: Progress | None = None) -> ReconstructionResult:
    """Run every stage on `session` (scanmap.session.Session) and write the results into `out`."""
    from .obstacles.stage import export_stage, obstacle_stage
    from .poses import prior_poses
    from .registration import FrameCloud, register

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    prog = progress or (lambda stage, i, n: None)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()

    records = session.frames[::max(1, cfg.reconstruct.frame_step)]
    if cfg.reconstruct.max_frames > 0:
        records = records[:cfg.reconstruct.max_frames]
    if not records:
        raise ScanmapError(f"{session.path}: no frames to reconstruct")
    sub = type("SessionView", (), {})()
    sub.poses, sub.frames, sub.T_tracker_camera = session.poses, records, session.T_tracker_camera

    # 1. poses
    priors = prior_poses(sub, cfg.poses)
    timings["poses"] = time.perf_counter() - t0

    # 2. clouds for registration (downsampled, camera frame)
    t1 = time.perf_counter()
    reg_voxel = cfg.registration.voxels[-1]
    reg_clouds: list[FrameCloud | None] = []
    n_points = np.zeros(len(records), int)
    for k, rec in enumerate(records):
        try:
            fr = session.load_frame(rec)
        except ScanmapError as exc:
            warn(f"{session.name}: skipped {exc}")
            reg_clouds.append(None)
            continue
        c = clouds_mod.frame_to_cloud(fr.depth_m, session.camera, cfg.clouds, fr.valid, fr.amplitude)
        n_points[k] = len(c)
        near = np.linalg.norm(c.points, axis=1) <= cfg.registration.max_range
        p, n = downsample(c.points[near].astype(np.float64), c.normals[near].astype(np.float64), reg_voxel)
        reg_clouds.append(FrameCloud(p, n))
        prog("clouds", k + 1, len(records))
    timings["clouds"] = time.perf_counter() - t1

    # 3. registration
    t1 = time.perf_counter()
    reg = register(priors, reg_clouds, cfg.registration, progress=prog)
    timings["registration"] = time.perf_counter() - t1
    del reg_clouds

    # 2D stitching: panoramas and an image-based witness of the tracker's relative motion
    stitching_info = None
    if cfg.reconstruct.stitching:
        t1 = time.perf_counter()
        from pipelines.stitching.run import stitch_stage

        prog("stitching", 0, 1)
        try:
            stitching_info = stitch_stage(session, cfg.stitch, out)
        except ScanmapError as exc:
            warn(f"{session.name}: stitching skipped: {exc}")
            stitching_info = {"status": f"failed: {exc}"}
        prog("stitching", 1, 1)
        timings["stitching"] = time.perf_counter() - t1

    # 4. fusion (second pass over the frames with the final poses)
    t1 = time.perf_counter()
    fcfg = cfg.fusion
    fusion = VoxelFusion(fcfg.voxel_size, fcfg.buffer_points)
    tsdf_frames = [] if fcfg.tsdf_mesh else None
    used_idx = np.flatnonzero(reg.used)
    for k, fr in _readable_frames(session, records, used_idx, prog, "fusion"):
        c = clouds_mod.frame_to_cloud(fr.depth_m, session.camera, cfg.clouds, fr.valid, fr.amplitude,
                                      tentative=True).transformed(reg.T_world_camera[k])
        fusion.integrate(c.points, c.normals, c.weights, c.tentative)
        if tsdf_frames is not None:
            tsdf_frames.append(k)
    fused = fusion.result(min_frames=min(fcfg.min_frames, max(1, len(used_idx))),
                          tentative_min_frames=fcfg.tentative_min_frames)
    if len(fused) == 0:
        raise ScanmapError(f"{session.name}: the fused map is empty (no valid depth in {len(used_idx)} frames)")
    if fcfg.surface_projection:
        # far surfaces (walls at 5 m) have noise wider than a voxel: averaging across the surface
        # brings the map to millimetres; points far off their local plane are dropped as noise
        fused = denoise(fused, fcfg.projection_cells, fcfg.projection_drop, fcfg.tentative_drop)
    carved = 0
    if fcfg.carve_max_frames > 0:
        # third pass: voxels few frames saw, that other frames looked through, are ghosts
        from .fusion import free_space_votes

        cand = np.flatnonzero(fused.frames <= fcfg.carve_max_frames)
        depth_frames = ((fr.depth_m, fr.valid, reg.T_world_camera[k])
                        for k, fr in _readable_frames(session, records, used_idx, prog, "free space"))
        votes = free_space_votes(fused.points[cand], depth_frames, session.camera, fcfg.carve_tol_rel,
                                 fcfg.carve_tol_abs)
        ghost = np.zeros(len(fused), bool)
        ghost[cand[votes >= fcfg.carve_min_votes]] = True
        carved = int(ghost.sum())
        fused = fused.subset(~ghost)
    occupied = fused
    if fused.tentative is not None and cfg.obstacles.tentative_min_frames > 1:
        # a tentative voxel seen once is good enough to complete the map's surface, not to make a box
        # (junk under a table would join its legs into one)
        occupied = fused.subset(~fused.tentative | (fused.frames >= cfg.obstacles.tentative_min_frames))
    timings["fusion"] = time.perf_counter() - t1

    files: dict[str, str] = {}
    import open3d as o3d

    o3d.io.write_point_cloud(str(out / "map.ply"), fused.to_open3d(), write_ascii=False)
    files["map"] = "map.ply"
    if tsdf_frames is not None:
        t1 = time.perf_counter()
        from .fusion import tsdf_mesh

        frames = ((np.where(fr.valid, fr.depth_m, 0).astype(np.float32), reg.T_world_camera[k])
                  for k, fr in _readable_frames(session, records, tsdf_frames, prog, "tsdf"))
        try:
            mesh = tsdf_mesh(frames, session.camera, fcfg.tsdf_voxel, depth_max=cfg.clouds.max_range)
            o3d.io.write_triangle_mesh(str(out / "mesh.ply"), mesh)
            files["mesh"] = "mesh.ply"
        except ScanmapError as exc:
            warn(f"{session.name}: {exc}")
        timings["tsdf"] = time.perf_counter() - t1

    t_used = priors.t[used_idx]
    write_tum(out / "camera_poses.txt", t_used, reg.T_world_camera[used_idx])
    files["camera_poses"] = "camera_poses.txt"

    # 5. obstacles
    t1 = time.perf_counter()
    stage = obstacle_stage(session, occupied, reg.T_world_camera[used_idx], cfg, priors.t[used_idx])
    obstacles = stage.result
    timings["obstacles"] = time.perf_counter() - t1

    # 6. export
    t1 = time.perf_counter()
    files.update(export_stage(stage, occupied.normals, out, cfg))
    timings["export"] = time.perf_counter() - t1
    timings["total"] = time.perf_counter() - t0

    report = {
        "session": str(session.path), "kind": getattr(session, "kind", "scanmap"),
        "frames": len(records), "frames_used": int(reg.used.sum()),
        "points_per_frame_mean": float(n_points.mean()) if len(n_points) else 0.0,
        "map_points": len(fused), "voxel_size": fused.voxel, "free_space_removed": carved,
        "timings_s": timings,
        "faults": [e.to_dict() for e in priors.events],
        "segments": reg.segments,
        "icp_check": reg.checks,
        "frames_detail": [
            {"index": int(records[k].index), "t": float(priors.t[k]), "flags": priors.flag_names(k),
             "segment": int(priors.segment[k]), "status": reg.status[k], "used": bool(reg.used[k]),
             "correction_mm": float(1000 * reg.correction_m[k]), "correction_deg": float(reg.correction_deg[k]),
             "fitness": None if not np.isfinite(reg.fitness[k]) else float(reg.fitness[k])}
            for k in range(len(records))],
        "status_counts": {s: reg.status.count(s) for s in sorted(set(reg.status))},
        "obstacles": obstacles.stats if obstacles is not None else None,
        "stitching": stitching_info,
        "files": files,
        "config": config_to_dict(cfg),
    }
    if cfg.reconstruct.report:
        t1 = time.perf_counter()
        from .report import write_report

        write_report(out, report, fused, reg, priors, obstacles)
        files["report"] = "report.html"
        timings["report"] = time.perf_counter() - t1
    (out / "report.json").write_text(json.dumps(report, indent=1, default=float) + "\n")
    files["report_json"] = "report.json"
    return ReconstructionResult(out, report, files)
