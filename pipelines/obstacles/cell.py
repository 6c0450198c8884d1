"""The robot cell the obstacles are for: the export frame, the workspace crop and the robot, read
and checked before any work (a bad file is a one-line error, and nothing is written)."""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from scanmap.config import ObstaclesConfig
from scanmap.errors import ScanmapError

from .robot import RobotModel, load_robot

FRAMES = ("map", "floor", "robot", "reference")


class EmptyCropError(ScanmapError):
    """The crop box holds no map point: an error of the command, not a scene without obstacles."""


@dataclass
class Cell:
    frame: str                          # map, floor or robot
    T_base_map: np.ndarray | None       # (4, 4) robot base <- map (the tracking frame), from the calibration
    crop: np.ndarray | None             # (6,) x0 y0 z0 x1 y1 z1 in the export frame
    robot: RobotModel | None
    T_reference_map: np.ndarray | None = None  # (4, 4) frame "reference": the reference tracker <- map (issue 20)


def load_calibration(path: str | Path) -> np.ndarray:
    """T_base_vr (4, 4) of a `scanmap calibrate hand-eye` result."""
    p = Path(path)
    try:
        d = json.loads(p.read_text())
    except FileNotFoundError:
        raise ScanmapError(f"calibration {p} does not exist") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ScanmapError(f"calibration {p} is not JSON: {exc}") from None
    if not isinstance(d, dict) or "T_base_vr" not in d:
        raise ScanmapError(f"calibration {p} has no T_base_vr (write it with `scanmap calibrate hand-eye`)")
    try:
        T = np.asarray(d["T_base_vr"], dtype=float).reshape(4, 4)
    except (TypeError, ValueError):
        raise ScanmapError(f"calibration {p}: T_base_vr is not a 4x4 matrix") from None
    R = T[:3, :3]
    if not np.all(np.isfinite(T)) or not np.allclose(R @ R.T, np.eye(3), atol=1e-5) or np.linalg.det(R) < 0 \
            or not np.allclose(T[3], [0, 0, 0, 1]):
        raise ScanmapError(f"calibration {p}: T_base_vr is not a finite rigid transform")
    return T


def parse_crop(values) -> np.ndarray | None:
    """(6,) crop box x0 y0 z0 x1 y1 z1, or None for an empty list."""
    if values is None or len(values) == 0:
        return None
    c = np.asarray(values, dtype=float)
    if c.shape != (6,) or not np.all(np.isfinite(c)):
        raise ScanmapError(f"crop must be six numbers x0,y0,z0,x1,y1,z1, got {list(values)}")
    if np.any(c[3:] <= c[:3]):
        raise ScanmapError(f"crop box {c.tolist()} is empty (each of x1, y1, z1 must exceed x0, y0, z0)")
    return c


def load_cell(cfg: ObstaclesConfig) -> Cell:
    T = load_calibration(cfg.calibration) if cfg.calibration else None
    frame = cfg.frame if cfg.frame != "auto" else ("robot" if T is not None else "map")
    if frame not in FRAMES:
        raise ScanmapError(f"frame must be one of {', '.join(FRAMES)} (or auto), got {cfg.frame!r}")
    if frame == "robot" and T is None:
        raise ScanmapError("frame robot needs --calibration CAL.json (the robot base in the map)")
    robot = None
    if cfg.robot_urdf or cfg.robot_joints:
        if not (cfg.robot_urdf and cfg.robot_joints):
            raise ScanmapError("--robot and --joints go together (the URDF and its joint angles)")
        if T is None:
            raise ScanmapError("--robot needs --calibration CAL.json (where the robot's base is in the map)")
        robot = load_robot(cfg.robot_urdf, cfg.robot_joints)
    return Cell(frame, T, parse_crop(cfg.crop), robot)


def crop_mask(p: np.ndarray, crop: np.ndarray) -> np.ndarray:
    """(n,) bool: points (n, 3) inside the crop box (6,)."""
    return np.all((p >= crop[:3]) & (p <= crop[3:]), axis=1)
