"""The obstacle stage as reconstruct calls it: a fused map and the camera poses in, obstacles out;
and their exports, in the frame the cell asks for (map, floor, robot base)."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from scanmap import geometry
from scanmap.camera import pixel_pitch
from scanmap.config import Config
from scanmap.errors import ScanmapError, warn
from scanmap.obstacles import transform_scene

from . import MapInput, ObstacleResult, box_table, find_obstacles
from .cell import Cell, EmptyCropError, crop_mask, load_cell
from .robot import robot_points


@dataclass
class ObstacleStage:
    """The stage's result: the obstacles (map frame) and what the exports need."""
    result: ObstacleResult | None
    cell: Cell
    T_out_map: np.ndarray              # (4, 4) export frame <- map
    points: np.ndarray                 # (n, 3) the map points the stage saw (map frame)
    normals: np.ndarray | None         # (n, 3)
    camera_positions: np.ndarray       # (k, 3) map frame
    robot_points: int = 0


def cameras_up(T_world_camera: np.ndarray) -> np.ndarray:
    """Mean 'up' (3,) of the cameras (optical frame: y points down): a weak hint only, a hand-held
    camera is turned."""
    up = -T_world_camera[:, :3, 1].mean(axis=0)
    n = np.linalg.norm(up)
    return up / n if n > 1e-6 else np.array([0.0, 0.0, 1.0])


def _keep(points: np.ndarray, cell: Cell, cfg: Config, t_frames: np.ndarray | None) -> tuple[np.ndarray, int]:
    """(n,) bool: the points that may make obstacles (in the crop, not the robot's), and the robot's count."""
    keep = np.ones(len(points), bool)
    n_robot = 0
    if cell.robot is not None:
        robot = robot_points(geometry.transform_points(cell.T_base_map, points), cell.robot,
                             cfg.obstacles.robot_margin, t_frames)
        keep &= ~robot
        n_robot = int(robot.sum())
    if cell.crop is not None and cell.frame != "floor":
        T = cell.T_base_map if cell.frame == "robot" else np.eye(4)
        if cell.frame == "reference":
            T = cell.T_reference_map
        keep &= crop_mask(geometry.transform_points(T, points), cell.crop)
        if not keep.any():
            raise EmptyCropError(f"the crop box {cell.crop.tolist()} ({cell.frame} frame) holds none of the "
                                 f"{len(points)} map points")
    return keep, n_robot


def run_obstacles(session, occupied, T_world_camera: np.ndarray, cfg: Config,
                  t_frames: np.ndarray | None = None) -> ObstacleStage:
    """Obstacles of the fused map `occupied` (pipelines.fusion map: points, normals, voxel, frames)
    seen by cameras at T_world_camera (k, 4, 4) at times t_frames (k,); result None (with a warning)
    when there are none to find. A bad cell (calibration, URDF, joints, an empty crop) raises."""
    cell = load_cell(cfg.obstacles)
    if cell.frame == "reference":
        from ..reference import T_reference_map
        cell.T_reference_map = T_reference_map(session)
    keep, n_robot = _keep(occupied.points, cell, cfg, t_frames)
    m = MapInput(occupied.points, occupied.voxel, normals=occupied.normals, frames=occupied.frames, seen=occupied.frames,
                 camera_positions=T_world_camera[:, :3, 3], pixel_angle=pixel_pitch(session.camera),
                 registration_error=cfg.registration.expected_pose_error, up_hint=cameras_up(T_world_camera),
                 up=np.array([0.0, 0.0, 1.0]) if session.tracking_frame in cfg.obstacles.gravity_frames else None,
                 keep=keep, crop_F=cell.crop if cell.frame == "floor" else None,
                 T_world_anchor=None if cell.T_reference_map is None else geometry.invert(cell.T_reference_map))
    try:
        res = find_obstacles(m, cfg.obstacles)
    except EmptyCropError:
        raise
    except ScanmapError as exc:
        warn(f"{session.name}: no obstacles: {exc}")
        res = None
    T_out_map = np.eye(4)
    if cell.frame == "robot":
        T_out_map = cell.T_base_map
    elif cell.frame == "reference":
        T_out_map = cell.T_reference_map
    elif cell.frame == "floor" and res is not None:
        T_out_map = geometry.invert(res.T_world_floor)
    if res is not None:
        res.stats["robot_points_removed"] = n_robot
        res.stats["frame"] = cell.frame
        res.stats["T_frame_map"] = T_out_map.tolist()
        res.stats["box_list"] = box_table(transform_scene(res.scene, T_out_map, cell.frame), res.boxes_F,
                                          res.box_counts)
    return ObstacleStage(res, cell, T_out_map, occupied.points, occupied.normals, T_world_camera[:, :3, 3], n_robot)


def facing_camera(points: np.ndarray, normals: np.ndarray | None, cams: np.ndarray, chunk: int = 4000) -> np.ndarray:
    """(n,) index of the camera each point (n, 3) was most likely seen from: the one its normal faces
    most squarely (the nearest without normals)."""
    from scipy.spatial import cKDTree

    if normals is None:
        return cKDTree(cams).query(points)[1]
    # (c, k) products by matrix multiplication, not a (c, k, 3) array of offsets: d.n = c.n - p.n and
    # |d|^2 = |c|^2 - 2 c.p + |p|^2, about the cameras' mean so the expansion keeps its precision
    o = cams.mean(axis=0)
    C = np.asarray(cams, float) - o
    cc = np.einsum("kj,kj->k", C, C)
    out = np.empty(len(points), np.int64)
    for a in range(0, len(points), chunk):
        P, N = np.asarray(points[a:a + chunk], float) - o, np.asarray(normals[a:a + chunk], float)
        dn = N @ C.T - np.einsum("cj,cj->c", P, N)[:, None]                 # (c, k)
        r = np.sqrt(np.maximum(cc[None, :] - 2.0 * (P @ C.T) + np.einsum("cj,cj->c", P, P)[:, None], 0.0))
        out[a:a + chunk] = np.argmax(np.abs(dn) / np.maximum(r, 1e-9) - 0.05 * r, axis=1)   # nearer breaks near-ties
    return out


def export_obstacles(stage: ObstacleStage, out: Path, cfg: Config, name: str = "") -> dict[str, str]:
    """Write the obstacle exports (the planners' formats, obstacles.bt, obstacles.binvox) in the
    cell's frame; returns {kind: file name}. name: model name and prefix of the export names."""
    from pipelines.export import write_exports

    res = stage.result
    if res is None:
        return {}
    scene = transform_scene(res.scene, stage.T_out_map, stage.cell.frame)
    files = {f: p.name for f, p in write_exports(scene, out, cfg.reconstruct.exports, name,
                                                  cfg.reconstruct.export_floor).items()}
    ocfg = cfg.obstacles
    if not (ocfg.octomap or ocfg.voxels) or res.occupied is None or not res.occupied.any():
        return files
    resolution = ocfg.occupancy_resolution or ocfg.grid
    occ = np.flatnonzero(res.occupied)
    p_out = geometry.transform_points(stage.T_out_map, stage.points[occ])
    if ocfg.voxels:
        from pipelines.export.voxels import export_binvox

        files["voxels"] = export_binvox(out / "obstacles.binvox", np.floor(p_out / resolution), resolution).name
    if ocfg.octomap:
        from pipelines.export.octomap import export_octomap

        cams_out = geometry.transform_points(stage.T_out_map, stage.camera_positions)
        normals = stage.normals
        seen_from = facing_camera(stage.points[occ], None if normals is None else normals[occ], stage.camera_positions)
        try:
            files["octomap"] = export_octomap(out / "obstacles.bt", p_out, cams_out, seen_from, resolution).name
        except ScanmapError as exc:
            warn(f"no obstacles.bt: {exc}")
    return files
