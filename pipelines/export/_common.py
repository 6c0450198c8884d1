"""Helpers shared by the planner-format exporters (pure functions, no filesystem)."""
from __future__ import annotations

import re

import numpy as np

from scanmap.errors import ScanmapError
from scanmap.obstacles import validate_scene


def checked(scene):
    """Validate `scene` before writing it: planners silently accept zero or negative sizes."""
    validate_scene(scene)
    for box in scene.boxes:
        T = np.asarray(box.T_world_box, dtype=float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ScanmapError(f"box {box.name!r} has a non-finite or malformed pose: {T.tolist()}")
    return scene


def fmt(values, precision: int = 6) -> str:
    """Space-separated numbers, `-0` folded to `0` so outputs diff cleanly."""
    out = []
    for v in np.atleast_1d(np.asarray(values, dtype=float)):
        s = f"{v:.{precision}f}".rstrip("0").rstrip(".")
        out.append("0" if s in ("-0", "") else s)
    return " ".join(out)


def rpy(R: np.ndarray) -> np.ndarray:
    """(3,3) rotation -> (3,) roll pitch yaw in radians, R = Rz(yaw) Ry(pitch) Rx(roll) (SDF/URDF)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(np.asarray(R, dtype=float)).as_euler("xyz")


def quat_xyzw(R: np.ndarray) -> np.ndarray:
    """(3,3) rotation -> (4,) quaternion x y z w."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(np.asarray(R, dtype=float)).as_quat()


def plane_pose(normal, offset: float):
    """Plane n.x + d = 0 -> (point on plane closest to the origin (3,), R (3,3) whose z is n)."""
    n = np.asarray(normal, dtype=float)
    n = n / np.linalg.norm(n)
    point = -float(offset) * n
    helper = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, n)
    x /= np.linalg.norm(x)
    y = np.cross(n, x)
    return point, np.column_stack([x, y, n])


MODEL_NAME = "scanmap_obstacles"  # the model / robot / scene name when no prefix is given


def model_names(name: str | None) -> tuple[str, str]:
    """(model name, prefix of every other name) of an export named `name`: ("cell_7", "cell_7_"), or
    (MODEL_NAME, "") without a name. Every format uses the same pair, so one scan's obstacles carry the
    same names in Gazebo, MuJoCo, PyBullet and MoveIt, and two scans loaded side by side do not clash."""
    if not name:
        return MODEL_NAME, ""
    model = safe_name(name, MODEL_NAME)
    return model, f"{model}_"


def safe_name(name: str, fallback: str) -> str:
    """Names usable as XML attribute values and MoveIt ids (no whitespace)."""
    s = re.sub(r"[^A-Za-z0-9_.-]", "_", str(name or ""))
    return s or fallback


def unique_names(items, prefix: str) -> list[str]:
    seen: dict[str, int] = {}
    out = []
    for i, item in enumerate(items):
        base = safe_name(getattr(item, "name", ""), f"{prefix}_{i}")
        n = seen.get(base, 0)
        seen[base] = n + 1
        out.append(base if n == 0 else f"{base}_{n}")
    return out
