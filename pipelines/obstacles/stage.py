"""The obstacle stage as reconstruct calls it: a fused map and the camera poses in, obstacles out."""
from __future__ import annotations

import numpy as np

from scanmap.camera import pixel_pitch
from scanmap.config import Config
from scanmap.errors import ScanmapError, warn

from . import MapInput, ObstacleResult, find_obstacles


def cameras_up(T_world_camera: np.ndarray) -> np.ndarray:
    """Mean 'up' (3,) of the cameras (optical frame: y points down): a weak hint only, a hand-held
    camera is turned."""
    up = -T_world_camera[:, :3, 1].mean(axis=0)
    n = np.linalg.norm(up)
    return up / n if n > 1e-6 else np.array([0.0, 0.0, 1.0])


def obstacle_stage(session, occupied, T_world_camera: np.ndarray, cfg: Config) -> ObstacleResult | None:
    """Obstacles of the fused map `occupied` (pipelines.fusion map: points, normals, voxel) seen by
    cameras at T_world_camera (k, 4, 4); None (with a warning) when there are none to find."""
    m = MapInput(occupied.points, occupied.voxel, normals=occupied.normals, seen=occupied.frames,
                 camera_positions=T_world_camera[:, :3, 3], pixel_angle=pixel_pitch(session.camera),
                 registration_error=cfg.registration.expected_pose_error, up_hint=cameras_up(T_world_camera),
                 up=np.array([0.0, 0.0, 1.0]) if session.tracking_frame in cfg.obstacles.gravity_frames else None)
    try:
        return find_obstacles(m, cfg.obstacles)
    except ScanmapError as exc:
        warn(f"{session.name}: no obstacles: {exc}")
        return None
