"""The reconstruction: a Session in, a fused map, obstacles, exports and a report out.

Stages, each a function below with its config section, its inputs and its outputs:

    frames      Session, [reconstruct]           -> the Session restricted to the frames used
    poses       Session, [poses]                 -> PriorPoses (tracker poses, fault flags)
    clouds      Session, [clouds] [registration] -> RegistrationClouds (coarse clouds, camera frame)
    registration PriorPoses, clouds              -> RegistrationResult (final T_world_camera)
    stitching   Session, [stitch]                -> panoramas + homography check (a dict)
    fusion      Session, poses, [fusion]         -> FusionOutput (the fused map)
    tsdf        Session, poses, [fusion]         -> mesh.ply
    obstacles   FusedMap, poses, [obstacles]     -> ObstacleStage (boxes, floor frame, the cell: frame, crop, robot)
    export      ObstacleStage, [reconstruct]     -> planner files, obstacles.bt, obstacles.binvox (cell frame)
    report      everything above                 -> report.json, report.html

The pipeline receives an opened Session and never opens devices. Every pass (coarse clouds,
stitching, fusion, free space, TSDF) loads frames through the Session, which keeps the decoded
frames in memory up to ``[reconstruct] frame_cache_mb``: a frame is read and decoded once, and
memory stays bounded whatever the length of the recording.
"""
from __future__ import annotations

import dataclasses
import json
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from scanmap import geometry
from scanmap.config import CloudConfig, Config, FusionConfig, ReconstructConfig, RegistrationConfig
from scanmap.errors import ScanmapError, warn
from scanmap.memory import trim_heap

from . import clouds as clouds_mod
from .fusion import FusedMap, VoxelFusion, denoise, unique_voxels, voxel_keys

Progress = Callable[[str, int, int], None]


@dataclass
class ReconstructionResult:
    out: Path
    report: dict
    files: dict[str, str] = field(default_factory=dict)


@dataclass
class RegistrationClouds:
    """Output of the clouds stage: one downsampled cloud per frame (None where the frame did not load),
    the number of certain points each frame gave before downsampling `(m,) int`, and the frames' full
    clouds (camera frame, tentative points flagged) kept for fusion within a memory bound."""
    clouds: list
    points_per_frame: np.ndarray
    camera_clouds: dict = field(default_factory=dict)


@dataclass
class FusionOutput:
    """Output of the fusion stage: the map, the ghost voxels free space removed, and the positions
    (into the session's frames) of the frames that were fused."""
    fused: FusedMap
    free_space_removed: int
    fused_frames: list[int]


def _timed_call(timings: dict[str, float], name: str, fn: Callable, *args):
    with timed(timings, name):
        return fn(*args)


@contextmanager
def timed(timings: dict[str, float], name: str) -> Iterator[None]:
    """Record the wall time of the block in ``timings[name]`` (seconds), also when it raises."""
    t0 = time.perf_counter()
    try:
        yield
    finally:
        timings[name] = time.perf_counter() - t0


def _no_progress(stage: str, i: int, n: int) -> None:
    pass


def _started(fn: Callable, workers: int) -> Callable:
    """A callable returning ``fn()``: with ``workers`` >= 2 (0: the process's thread share, see
    scanmap.threads) computed from now on in a thread, beside the caller's stages (numpy, OpenCV and
    Open3D release the GIL in their loops); else when asked for."""
    from scanmap import threads

    if (workers or threads.available()) < 2:
        return fn
    from concurrent.futures import ThreadPoolExecutor

    pool = ThreadPoolExecutor(1, thread_name_prefix="scanmap-stage")
    future = pool.submit(fn)
    pool.shutdown(wait=False)
    return future.result


def downsample(points: np.ndarray, normals: np.ndarray, voxel: float):
    """Voxel means of points (n, 3) and normals (n, 3) (numpy, one sort)."""
    if len(points) == 0:
        return points, normals
    keys = voxel_keys(points, voxel)
    uk, inv, cnt = unique_voxels(keys)
    m = len(uk)
    p = np.stack([np.bincount(inv, points[:, i], m) for i in range(3)], axis=1) / cnt[:, None]
    n = np.stack([np.bincount(inv, normals[:, i], m) for i in range(3)], axis=1)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    return p, n


def _readable_frames(session, positions, prog: Progress, stage: str):
    """(position, Frame) of session.frames[positions] that load, reporting progress per frame; a frame
    that does not load is skipped here (the clouds stage, the first pass, already warned about it)."""
    for j, k in enumerate(positions):
        try:
            fr = session.load_frame(session.frames[k])
        except ScanmapError:
            continue
        yield k, fr
        prog(stage, j + 1, len(positions))
        _trim_every(j)


def _trim_every(j: int, frames: int = 16) -> None:
    """trim_heap after every ``frames``-th frame of a pass: the frames' freed arrays are re-used from
    the heap's free lists in no order, so without it the pass's resident set creeps up to all the
    heap's free memory (measured: 0.6 GB used, 3.4 GB resident, fusion of 400 frames at 640 x 480)."""
    if j % frames == frames - 1:
        trim_heap()


def write_tum(path: Path, t: np.ndarray, T_map_camera: np.ndarray) -> None:
    """camera_poses.txt: one line `t tx ty tz qx qy qz qw` per pose (camera to map)."""
    p, q = geometry.pose7_from_T(T_map_camera)
    lines = ["# t tx ty tz qx qy qz qw (camera to map)"]
    lines += [f"{ti:.6f} {x[0]:.6f} {x[1]:.6f} {x[2]:.6f} {r[0]:.8f} {r[1]:.8f} {r[2]:.8f} {r[3]:.8f}"
              for ti, x, r in zip(t, p, q)]
    path.write_text("\n".join(lines) + "\n")


# ---------------------------------------------------------------------------------------------- stages

def select_frames(session, cfg: ReconstructConfig):
    """The session restricted to every ``frame_step``-th frame, at most ``max_frames`` of them, its
    decoded frames kept in memory (``frame_cache_mb``) so each is read once, not once per pass."""
    records = session.frames[::max(1, cfg.frame_step)]
    if cfg.max_frames > 0:
        records = records[:cfg.max_frames]
    if not records:
        raise ScanmapError(f"{session.path}: no frames to reconstruct")
    return session.subset(records).cache_frames(cfg.frame_cache_mb * 2 ** 20)


def fusion_cloud(session, frame, cfg: CloudConfig):
    """A frame's full cloud in the camera frame, tentative points (the relaxed flying-pixel test)
    flagged: what fusion integrates; its certain points are what registration aligns."""
    return clouds_mod.frame_to_cloud(frame.depth_m, session.camera, cfg, frame.valid, frame.amplitude,
                                     tentative=True)


def cloud_stage(session, cfg: CloudConfig, reg_cfg: RegistrationConfig, prog: Progress,
                keep_bytes: int = 0) -> RegistrationClouds:
    """First pass over the frames: each frame's cloud is made once; its certain points within
    ``reg_cfg.max_range``, downsampled to the finest registration voxel (camera frame), are for
    registration, and the whole cloud is kept for fusion while the kept clouds stay under
    ``keep_bytes``. A frame that does not load is warned about and left None."""
    from .registration import FrameCloud

    voxel = reg_cfg.voxels[-1]
    out = RegistrationClouds([], np.zeros(len(session.frames), int))
    kept = 0
    for k, rec in enumerate(session.frames):
        try:
            fr = session.load_frame(rec)
        except ScanmapError as exc:
            warn(f"{session.name}: skipped {exc}")
            out.clouds.append(None)
            continue
        c = fusion_cloud(session, fr, cfg)
        certain = np.ones(len(c), bool) if c.tentative is None else ~c.tentative
        out.points_per_frame[k] = int(certain.sum())
        near = certain & (np.sqrt(clouds_mod.dot3(c.points.T, c.points.T)) <= reg_cfg.max_range)
        p, n = downsample(np.compress(near, c.points, axis=0).astype(np.float64),
                          np.compress(near, c.normals, axis=0).astype(np.float64), voxel)
        out.clouds.append(FrameCloud(p, n))
        # kept without its pixel indices (fusion does not use them) and with the recorded amplitude's
        # uint16 (fusion reads it as float64 either way, exactly): 31 instead of 41 bytes a point
        amp = c.amplitude
        if amp is not None and fr.amplitude is not None and fr.amplitude.dtype == np.uint16:
            amp = amp.astype(np.uint16)
        c = dataclasses.replace(c, pixels=None, amplitude=amp)
        size = sum(a.nbytes for a in (c.points, c.normals, c.weights, c.tentative, c.amplitude) if a is not None)
        if kept + size <= keep_bytes:
            out.camera_clouds[k] = c
            kept += size
        prog("clouds", k + 1, len(session.frames))
        _trim_every(k)
    return out


def stitching_stage(session, cfg, out: Path, prog: Progress, merge_after=None) -> dict:
    """Panoramas of the amplitude images and an image-based witness of the tracker's relative motion
    (pipelines.stitching); a session stitching cannot use gives a status, not an error. merge_after:
    see pipelines.stitching.run.run_stitching."""
    from .stitching.run import stitch_stage

    prog("stitching", 0, 1)
    try:
        info = stitch_stage(session, cfg, out, merge_after=merge_after)
    except ScanmapError as exc:
        warn(f"{session.name}: stitching skipped: {exc}")
        info = {"status": f"failed: {exc}"}
    prog("stitching", 1, 1)
    return info


def fusion_stage(session, T_world_camera: np.ndarray, used: np.ndarray, cfg: FusionConfig,
                 cloud_cfg: CloudConfig, prog: Progress, camera_clouds: dict | None = None,
                 T_grid_world: np.ndarray | None = None) -> FusionOutput:
    """Second pass: the used frames' clouds (tentative points kept; from ``camera_clouds`` where the
    clouds stage kept them, consumed here) fused at their final poses ``T_world_camera (m, 4, 4)``;
    then surface projection and free-space carving. T_grid_world (4, 4): the frame the voxel grid and
    the surface projection's cells are fixed to (None: the map frame)."""
    fusion = VoxelFusion(cfg.voxel_size, cfg.buffer_points)
    used_idx = np.flatnonzero(used)
    camera_clouds = {} if camera_clouds is None else camera_clouds
    fused_frames = []
    for k, c in _fusion_clouds(session, used_idx, camera_clouds, cloud_cfg, prog):
        c = c.transformed(T_world_camera[k] if T_grid_world is None else T_grid_world @ T_world_camera[k])
        fusion.integrate(c.points, c.normals, c.weights, c.tentative, c.amplitude)
        fused_frames.append(k)
    fused = fusion.result(min_frames=min(cfg.min_frames, max(1, len(used_idx))),
                          tentative_min_frames=cfg.tentative_min_frames)
    if len(fused) == 0:
        raise ScanmapError(f"{session.name}: the fused map is empty (no valid depth in {len(used_idx)} frames)")
    if cfg.surface_projection:
        # far surfaces (walls at 5 m) have noise wider than a voxel: averaging across the surface
        # brings the map to millimetres; points far off their local plane are dropped as noise
        fused = denoise(fused, cfg.projection_cells, cfg.projection_drop, cfg.tentative_drop)
    if T_grid_world is not None:    # back into the map frame
        T_world_grid = geometry.invert(T_grid_world)
        fused = fused.moved(geometry.transform_points(T_world_grid, fused.points), fused.normals @ T_world_grid[:3, :3].T)
    carved = 0
    if cfg.carve_max_frames > 0:
        fused, carved = carve_free_space(session, fused, T_world_camera, used_idx, cfg, prog)
    return FusionOutput(fused, carved, fused_frames)


def _fusion_clouds(session, positions, camera_clouds: dict, cfg: CloudConfig, prog: Progress):
    """(position, camera-frame Cloud) of the frames at ``positions`` that load: the kept cloud if there
    is one (dropped from ``camera_clouds`` as it is used), else made again from the frame."""
    for j, k in enumerate(positions):
        c = camera_clouds.pop(k, None)
        if c is None:
            try:
                c = fusion_cloud(session, session.load_frame(session.frames[k]), cfg)
            except ScanmapError:
                continue    # the clouds stage warned about it
        yield k, c
        prog("fusion", j + 1, len(positions))
        _trim_every(j)


def carve_free_space(session, fused: FusedMap, T_world_camera: np.ndarray, positions, cfg: FusionConfig,
                     prog: Progress) -> tuple[FusedMap, int]:
    """Third pass: voxels few frames saw, that other frames looked through, are ghosts; returns the
    map without them and how many were removed."""
    from .fusion import free_space_votes

    cand = np.flatnonzero(fused.frames <= cfg.carve_max_frames)
    depth_frames = ((fr.depth_m, fr.valid, T_world_camera[k])
                    for k, fr in _readable_frames(session, positions, prog, "free space"))
    votes = free_space_votes(fused.points[cand], depth_frames, session.camera, cfg.carve_tol_rel, cfg.carve_tol_abs)
    ghost = np.zeros(len(fused), bool)
    ghost[cand[votes >= cfg.carve_min_votes]] = True
    return fused.subset(~ghost), int(ghost.sum())


def tsdf_stage(session, T_world_camera: np.ndarray, positions: list[int], cfg: FusionConfig,
               depth_max: float, out: Path, prog: Progress) -> str | None:
    """Fourth pass: a TSDF mesh of the fused frames, written to mesh.ply; returns its name or None."""
    import open3d as o3d

    from .fusion import tsdf_mesh

    frames = ((np.where(fr.valid, fr.depth_m, 0).astype(np.float32), T_world_camera[k])
              for k, fr in _readable_frames(session, positions, prog, "tsdf"))
    try:
        mesh = tsdf_mesh(frames, session.camera, cfg.tsdf_voxel, depth_max=depth_max)
    except ScanmapError as exc:
        warn(f"{session.name}: {exc}")
        return None
    o3d.io.write_triangle_mesh(str(out / "mesh.ply"), mesh)
    return "mesh.ply"


def obstacle_stage(session, fused: FusedMap, T_world_camera: np.ndarray, t_frames: np.ndarray, cfg: Config):
    """Conservative boxes from the map's occupied voxels, seen from the cameras ``T_world_camera
    (k, 4, 4)`` at times ``t_frames (k,)``, for the cell of ``[obstacles]`` (frame, crop, robot):
    a pipelines.obstacles.stage.ObstacleStage, its result None (with a warning) when the map gives none."""
    from .obstacles.stage import run_obstacles

    occupied = fused
    if fused.tentative is not None and cfg.obstacles.tentative_min_frames > 1:
        # a tentative voxel seen once is good enough to complete the map's surface, not to make a box
        # (junk under a table would join its legs into one)
        occupied = fused.subset(~fused.tentative | (fused.frames >= cfg.obstacles.tentative_min_frames))
    return run_obstacles(session, occupied, T_world_camera, cfg, t_frames)


def export_stage(stage, out: Path, cfg: Config, name: str = "") -> dict[str, str]:
    """The planner exports of the obstacle scene (and obstacles.bt, obstacles.binvox) in the cell's
    frame; {format: file name}. name: the session's, the default model name and prefix of the export names."""
    from .obstacles.stage import export_obstacles

    return export_obstacles(stage, out, cfg, cfg.reconstruct.export_name or name)


def write_map(fused: FusedMap, out: Path) -> str:
    from .export.ply import write_map_ply

    write_map_ply(out / "map.ply", fused)  # float32 with the fusion's fields (pipelines.export.ply)
    return "map.ply"


# ------------------------------------------------------------------------------------------ composition

def reconstruct(session, cfg: Config, out: str | Path, progress: Progress | None = None) -> ReconstructionResult:
    """Run every stage on `session` (scanmap.session.Session) and write the results into `out`."""
    from scanmap.blas import one_blas_thread

    registered = threading.Event()      # set after registration, or on any way out (no thread left waiting)
    try:
        with one_blas_thread():     # the stages' BLAS calls are small: a second thread only spins (scanmap.blas)
            return _reconstruct(session, cfg, out, progress, registered)
    finally:
        registered.set()


def _reconstruct(session, cfg: Config, out: str | Path, progress: Progress | None,
                 registered: threading.Event) -> ReconstructionResult:
    from .poses import prior_poses
    from .reference import apply_reference, grid_frame, smooth_priors
    from .registration import register
    from .report import build_report
    from .texture import LazyKeypoints
    from .time_offset import resolve_time_offset

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    prog = progress or _no_progress
    timings: dict[str, float] = {}
    files: dict[str, str] = {}
    t0 = time.perf_counter()

    view = select_frames(session, cfg.reconstruct)
    with timed(timings, "poses"):
        view, reference = apply_reference(view, cfg)   # a static reference tracker cancels re-solves
        priors = prior_poses(view, cfg.poses)
    stitching = None
    if cfg.reconstruct.stitching:    # needs only the frames and the tracker: independent of the stages below
        # its merged panoramas wait for registration: their images (0.6 GiB at 400 frames of 640 x 480)
        # on top of the clouds' and registration's peak took it 2.9 -> 3.4 GiB
        stitched = _started(lambda: _timed_call(timings, "stitching", stitching_stage, view, cfg.stitch, out, prog,
                                                registered.wait), cfg.reconstruct.workers)
    with timed(timings, "clouds"):
        clouds = cloud_stage(view, cfg.clouds, cfg.registration, prog, cfg.reconstruct.cloud_cache_mb * 2 ** 20)
    trim_heap()     # the frames' temporaries: their pages back before registration builds its own
    with timed(timings, "time_offset"):   # the priors resampled at frame time + the camera-tracker offset
        priors, time_offset = resolve_time_offset(view, priors, clouds.clouds, cfg)
    priors = smooth_priors(priors, view, reference, cfg)    # with a reference: the camera tracker's jitter
    trim_heap()
    with timed(timings, "registration"):
        reg = register(priors, clouds.clouds, cfg.registration, progress=prog,
                       keypoints=LazyKeypoints(view, cfg.stitch) if cfg.registration.texture else None)
    clouds.clouds = []  # the coarse clouds are done; keep memory bounded by the map
    trim_heap()         # ... and give their pages back (scanmap.memory)
    registered.set()
    with timed(timings, "fusion"):
        fusion = fusion_stage(view, reg.T_world_camera, reg.used, cfg.fusion, cfg.clouds, prog, clouds.camera_clouds,
                              grid_frame(view, cfg.reference))    # voxels fixed to a reference tracker
    clouds.camera_clouds = {}  # frames registration did not use
    trim_heap()
    files["map"] = write_map(fusion.fused, out)
    if cfg.fusion.tsdf_mesh:
        with timed(timings, "tsdf"):
            mesh = tsdf_stage(view, reg.T_world_camera, fusion.fused_frames, cfg.fusion, cfg.clouds.max_range, out, prog)
        if mesh:
            files["mesh"] = mesh
    used_idx = np.flatnonzero(reg.used)
    write_tum(out / "camera_poses.txt", priors.t[used_idx], reg.T_world_camera[used_idx])
    files["camera_poses"] = "camera_poses.txt"
    with timed(timings, "obstacles"):
        stage = obstacle_stage(view, fusion.fused, reg.T_world_camera[used_idx], priors.t[used_idx], cfg)
    obstacles = stage.result
    with timed(timings, "export"):
        files.update(export_stage(stage, out, cfg, session.name))
    if cfg.reconstruct.stitching:
        stitching = stitched()
    timings["total"] = time.perf_counter() - t0

    report = build_report(view, cfg, priors=priors, clouds=clouds, reg=reg, fusion=fusion, obstacles=obstacles,
                          stitching=stitching, files=files, timings=timings)
    report.update(time_offset.report_fields(), pose_decisions=reg.decisions)
    if reference is not None:
        report["reference"] = reference.to_dict()
    if cfg.reconstruct.report:
        from .report import write_report

        with timed(timings, "report"):
            write_report(out, report, fusion.fused, reg, priors, obstacles)
        files["report"] = "report.html"
    (out / "report.json").write_text(json.dumps(report, indent=1, default=float) + "\n")
    files["report_json"] = "report.json"
    return ReconstructionResult(out, report, files)
