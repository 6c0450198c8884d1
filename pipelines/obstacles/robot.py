"""The robot removed from its own map: its links posed by forward kinematics (yourdfpy + trimesh,
pip extra ``robot``), inflated by a margin, carve the map points they hold before boxes are made.

Joint configurations come from a CSV: a header naming the joints (a first column ``t`` optional),
then one line per configuration (one static line, or angles over time: every line's pose carves).
Each link's collision geometry (its visual geometry where it has none) is sampled on its surface;
a map point within margin of a sample is the robot's. The robot's points are its surface, so the
surface is what matters, and any geometry (primitives or meshes) is treated alike.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from scanmap.errors import ScanmapError

SHIPPED_ARM = Path(__file__).resolve().parents[2] / "scanmap" / "data" / "arm4.urdf"


@dataclass
class RobotModel:
    urdf: object                # yourdfpy.URDF
    joint_names: list[str]      # the CSV's joints (actuated joints of the URDF)
    configs: np.ndarray         # (k, j) joint values, one row per configuration
    times: np.ndarray | None    # (k,) s, if the CSV has a t column


def _yourdfpy():
    try:
        import yourdfpy
    except ImportError:
        raise ScanmapError("--robot needs yourdfpy (pip install 'scanmap[robot]')") from None
    return yourdfpy


def load_urdf(path: str | Path):
    """yourdfpy.URDF of `path` with its collision geometry; ScanmapError if it does not parse."""
    yourdfpy = _yourdfpy()
    path = Path(path)
    if not path.is_file():
        raise ScanmapError(f"robot URDF {path} does not exist")
    import xml.etree.ElementTree as ET

    try:   # strictly first: yourdfpy's parser recovers from broken XML
        root = ET.parse(path).getroot()
    except (ET.ParseError, OSError) as exc:
        raise ScanmapError(f"robot URDF {path} does not parse: {exc}") from None
    if root.tag != "robot":
        raise ScanmapError(f"robot URDF {path} does not parse: its root is <{root.tag}>, not <robot>")
    try:
        robot = yourdfpy.URDF.load(str(path), build_collision_scene_graph=True, load_collision_meshes=True)
    except Exception as exc:   # lxml, KeyError, ValueError ...: any parse failure is the file's
        raise ScanmapError(f"robot URDF {path} does not parse: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}") from None
    if not robot.link_map:
        raise ScanmapError(f"robot URDF {path} has no links")
    return robot


def parse_joints_csv(text: str, actuated: list[str], source: str = "joints") -> tuple[list[str], np.ndarray, np.ndarray | None]:
    """(joint names, configurations (k, j), times (k,) or None) of a joints CSV."""
    lines = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if len(lines) < 2:
        raise ScanmapError(f"{source}: needs a header of joint names and at least one line of angles")
    header = [h.strip() for h in lines[0].split(",")]
    has_t = header[0] == "t"
    names = header[1:] if has_t else header
    unknown = [n for n in names if n not in actuated]
    if unknown:
        raise ScanmapError(f"{source}: joints {unknown} are not joints of the robot (its joints: {actuated})")
    try:
        rows = np.array([[float(v) for v in ln.split(",")] for ln in lines[1:]])
    except ValueError as exc:
        raise ScanmapError(f"{source}: not a number: {exc}") from None
    if rows.ndim != 2 or rows.shape[1] != len(header):
        raise ScanmapError(f"{source}: every line needs {len(header)} values")
    if not np.all(np.isfinite(rows)):
        raise ScanmapError(f"{source}: non-finite joint value")
    return names, rows[:, 1:] if has_t else rows, rows[:, 0] if has_t else None


def load_robot(urdf_path: str | Path, joints_path: str | Path) -> RobotModel:
    robot = load_urdf(urdf_path)
    p = Path(joints_path)
    if not p.is_file():
        raise ScanmapError(f"joints file {p} does not exist")
    names, configs, times = parse_joints_csv(p.read_text(), list(robot.actuated_joint_names), str(p))
    return RobotModel(robot, names, configs, times)


def robot_surface(model: RobotModel, spacing: float = 0.01, times: np.ndarray | None = None) -> np.ndarray:
    """(m, 3) surface samples of the robot in its base frame over its configurations (the ones
    within times' span, if the CSV has times and times (k,) are given; else all of them)."""
    rows = model.configs
    if model.times is not None and times is not None and len(times):
        inside = (model.times >= times.min()) & (model.times <= times.max())
        if inside.any():
            rows = rows[inside]
    if len(rows) > 50:   # a long trajectory: 50 evenly spread poses
        rows = rows[np.linspace(0, len(rows) - 1, 50).round().astype(int)]
    robot = model.urdf
    pts = []
    local: dict[str, np.ndarray] = {}   # per geometry, sampled once: configurations only move it
    for q in rows:
        robot.update_cfg(dict(zip(model.joint_names, q)))
        scene = robot.collision_scene if robot.collision_scene is not None and robot.collision_scene.geometry else robot.scene
        for node in scene.graph.nodes_geometry:
            T_base_geom, geom_name = scene.graph.get(node)
            if geom_name not in local:
                local[geom_name] = _samples(scene.geometry[geom_name], spacing)
            pts.append(local[geom_name] @ T_base_geom[:3, :3].T + T_base_geom[:3, 3])
    return np.concatenate(pts) if pts else np.zeros((0, 3))


def _samples(mesh, spacing: float) -> np.ndarray:
    """Surface samples (m, 3) of a mesh in its own frame, about `spacing` apart, and its vertices."""
    import trimesh

    n = int(np.clip(mesh.area / spacing ** 2 * 2, 200, 400000))
    pts, _ = trimesh.sample.sample_surface(mesh, n, seed=0)
    return np.vstack([pts, mesh.vertices])


def robot_points(points_base: np.ndarray, model: RobotModel, margin: float,
                 times: np.ndarray | None = None, spacing: float = 0.01) -> np.ndarray:
    """(n,) bool: map points (n, 3) in the robot's base frame within margin of the robot's surface."""
    from scipy.spatial import cKDTree

    surf = robot_surface(model, spacing, times)
    if not len(surf) or not len(points_base):
        return np.zeros(len(points_base), bool)
    d, _ = cKDTree(surf).query(points_base, distance_upper_bound=margin + spacing)
    return d <= margin + 0.5 * spacing
