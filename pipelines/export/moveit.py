"""MoveIt `.scene` export in the current layout of PlanningScene::saveGeometryToStream
(moveit_core, since MoveIt 1.1 / MoveIt 2: object pose and subframe count per object).

    scene name
    * object id
    x y z                object pose (in the planning frame)
    qx qy qz qw
    1                    shape count
    box                  shape type (geometric_shapes' saveAsText) ...
    sx sy sz             ... and its dimensions (box = full sizes; plane = a b c d of ax+by+cz+d=0)
    0 0 0                shape pose relative to the object
    0 0 0 1
    r g b a              shape colour
    0                    subframe count
    .                    end of the scene

MoveIt tells this layout from the legacy one (no object pose, no subframes) by the spaces in the line
after the first `*`, so the object pose line must come first. Names follow the MJCF's
(`model_names`): the scene is called `{name}` and every object id is `{name}_{box}` (a planning scene
is one namespace: two scans' obstacles must not replace each other).
"""
from __future__ import annotations

import numpy as np

from ._common import checked, fmt, model_names, quat_xyzw, unique_names

_COLOUR = "0.8 0.3 0.2 0.6"
_IDENTITY_POSE = ["0 0 0", "0 0 0 1"]


def _pose(T) -> list[str]:
    T = np.asarray(T, dtype=float)
    return [fmt(T[:3, 3]), fmt(quat_xyzw(T[:3, :3]))]


def _object(name: str, kind: str, dims, T_world_object) -> list[str]:
    """One object with one shape at the object's origin and no subframes."""
    return [f"* {name}", *_pose(T_world_object), "1", kind, fmt(dims), *_IDENTITY_POSE, _COLOUR, "0"]


def export_moveit(scene, name: str | None = None) -> str:
    """ObstacleScene -> MoveIt .scene text (one object per obstacle).

    name: the scene's name and the prefix of the object ids (None: scanmap_obstacles, no prefix)."""
    checked(scene)
    model, p = model_names(name)
    lines = [model]
    for obj, box in zip(unique_names(scene.boxes, "box"), scene.boxes):
        lines += _object(p + obj, "box", box.size, box.T_world_box)
    for obj, cyl in zip(unique_names(scene.cylinders, "cylinder"), scene.cylinders):
        lines += _object(p + obj, "cylinder", [cyl.radius, cyl.length], cyl.T_world_cyl)
    for obj, sph in zip(unique_names(scene.spheres, "sphere"), scene.spheres):
        T = np.eye(4)
        T[:3, 3] = np.asarray(sph.center, dtype=float)
        lines += _object(p + obj, "sphere", [sph.radius], T)
    for obj, plane in zip(unique_names(scene.planes, "plane"), scene.planes):
        n = np.asarray(plane.normal, dtype=float)
        norm = np.linalg.norm(n)
        lines += _object(p + obj, "plane", [*(n / norm), plane.offset / norm], np.eye(4))
    lines += ["."]
    return "\n".join(lines) + "\n"
