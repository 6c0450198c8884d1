"""MoveIt `.scene` export (the text format of PlanningScene::saveGeometryToStream, one shape per object).

Per shape: type line, size line, position `x y z`, orientation `qx qy qz qw`, colour `r g b a`.
"""
from __future__ import annotations

import numpy as np

from ._common import checked, fmt, quat_xyzw, unique_names

SCENE_NAME = "scanmap_obstacles"
_COLOUR = "0.8 0.3 0.2 0.6"


def _shape(kind: str, dims, T) -> list[str]:
    T = np.asarray(T, dtype=float)
    return [kind, fmt(dims), fmt(T[:3, 3]), fmt(quat_xyzw(T[:3, :3])), _COLOUR]


def export_moveit(scene) -> str:
    """ObstacleScene -> MoveIt .scene text (box = full sizes; plane = a b c d of ax+by+cz+d=0)."""
    checked(scene)
    lines = [SCENE_NAME]
    for name, box in zip(unique_names(scene.boxes, "box"), scene.boxes):
        lines += [f"* {name}", "1", *_shape("box", box.size, box.T_world_box)]
    for name, cyl in zip(unique_names(scene.cylinders, "cylinder"), scene.cylinders):
        lines += [f"* {name}", "1", *_shape("cylinder", [cyl.radius, cyl.length], cyl.T_world_cyl)]
    for name, sph in zip(unique_names(scene.spheres, "sphere"), scene.spheres):
        T = np.eye(4)
        T[:3, 3] = np.asarray(sph.center, dtype=float)
        lines += [f"* {name}", "1", *_shape("sphere", [sph.radius], T)]
    for name, plane in zip(unique_names(scene.planes, "plane"), scene.planes):
        n = np.asarray(plane.normal, dtype=float)
        norm = np.linalg.norm(n)
        lines += [f"* {name}", "1", *_shape("plane", [*(n / norm), plane.offset / norm], np.eye(4))]
    lines += ["."]
    return "\n".join(lines) + "\n"
