"""URDF export: one fixed robot link carrying every obstacle as collision + visual.

URDF has no plane primitive, so planes (the floor) are left out; they are in obstacles.json / SDF / MJCF.
"""
from __future__ import annotations

from xml.sax.saxutils import quoteattr

import numpy as np

from ._common import checked, fmt, rpy, unique_names

ROBOT_NAME = "scanmap_obstacles"


def _origin(T) -> str:
    T = np.asarray(T, dtype=float)
    return f'<origin xyz="{fmt(T[:3, 3])}" rpy="{fmt(rpy(T[:3, :3]))}"/>'


def export_urdf(scene) -> str:
    """ObstacleScene -> URDF XML text (box sizes = full edge lengths)."""
    checked(scene)
    items: list[tuple[str, str, str]] = []
    for name, box in zip(unique_names(scene.boxes, "box"), scene.boxes):
        items.append((name, _origin(box.T_world_box), f'<box size="{fmt(box.size)}"/>'))
    for name, cyl in zip(unique_names(scene.cylinders, "cylinder"), scene.cylinders):
        items.append((name, _origin(cyl.T_world_cyl),
                      f'<cylinder radius="{fmt(cyl.radius)}" length="{fmt(cyl.length)}"/>'))
    for name, sph in zip(unique_names(scene.spheres, "sphere"), scene.spheres):
        T = np.eye(4)
        T[:3, 3] = np.asarray(sph.center, dtype=float)
        items.append((name, _origin(T), f'<sphere radius="{fmt(sph.radius)}"/>'))
    lines = [
        '<?xml version="1.0"?>',
        f"<!-- scanmap obstacles, frame {getattr(scene, 'frame', 'map')}; planes omitted (no URDF primitive) -->",
        f"<robot name={quoteattr(ROBOT_NAME)}>",
        '  <material name="obstacle"><color rgba="0.8 0.3 0.2 0.6"/></material>',
        '  <link name="obstacles">',
    ]
    for name, origin, geom in items:
        lines += [f"    <collision name={quoteattr(name)}>", f"      {origin}",
                  f"      <geometry>{geom}</geometry>", "    </collision>",
                  f"    <visual name={quoteattr(name)}>", f"      {origin}",
                  f"      <geometry>{geom}</geometry>", '      <material name="obstacle"/>', "    </visual>"]
    lines += ["  </link>", "</robot>", ""]
    return "\n".join(lines)
