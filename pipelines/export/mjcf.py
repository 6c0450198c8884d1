"""MJCF (MuJoCo) export: static world geoms. MuJoCo sizes are HALF-sizes; quaternions are w x y z."""
from __future__ import annotations

from xml.sax.saxutils import quoteattr

import numpy as np

from ._common import checked, fmt, plane_pose, quat_xyzw, unique_names

MODEL_NAME = "scanmap_obstacles"


def _pos_quat(T) -> str:
    T = np.asarray(T, dtype=float)
    q = quat_xyzw(T[:3, :3])
    return f'pos="{fmt(T[:3, 3])}" quat="{fmt([q[3], q[0], q[1], q[2]])}"'


def export_mjcf(scene) -> str:
    """ObstacleScene -> MJCF XML text (box size = half edge lengths, cylinder size = radius, half length)."""
    checked(scene)
    geoms: list[str] = []
    for name, box in zip(unique_names(scene.boxes, "box"), scene.boxes):
        half = 0.5 * np.asarray(box.size, dtype=float)
        geoms.append(f'<geom name={quoteattr(name)} type="box" size="{fmt(half)}" '
                     f'{_pos_quat(box.T_world_box)} material="obstacle"/>')
    for name, cyl in zip(unique_names(scene.cylinders, "cylinder"), scene.cylinders):
        geoms.append(f'<geom name={quoteattr(name)} type="cylinder" '
                     f'size="{fmt([cyl.radius, 0.5 * cyl.length])}" {_pos_quat(cyl.T_world_cyl)} material="obstacle"/>')
    for name, sph in zip(unique_names(scene.spheres, "sphere"), scene.spheres):
        geoms.append(f'<geom name={quoteattr(name)} type="sphere" size="{fmt(sph.radius)}" '
                     f'pos="{fmt(sph.center)}" material="obstacle"/>')
    for name, plane in zip(unique_names(scene.planes, "plane"), scene.planes):
        point, R = plane_pose(plane.normal, plane.offset)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, point
        # plane size: x/y half extents for rendering, then grid spacing; collision is infinite anyway
        geoms.append(f'<geom name={quoteattr(name)} type="plane" size="10 10 0.1" {_pos_quat(T)} material="floor"/>')
    lines = [
        f"<!-- scanmap obstacles, frame {getattr(scene, 'frame', 'map')}: box sizes are half-sizes -->",
        f"<mujoco model={quoteattr(MODEL_NAME)}>",
        "  <asset>",
        '    <material name="obstacle" rgba="0.8 0.3 0.2 0.6"/>',
        '    <material name="floor" rgba="0.5 0.5 0.5 1"/>',
        "  </asset>",
        "  <worldbody>",
        *[f"    {g}" for g in geoms],
        "  </worldbody>",
        "</mujoco>",
        "",
    ]
    return "\n".join(lines)
