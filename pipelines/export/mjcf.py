"""MJCF (MuJoCo) export: one static body of obstacle geoms. Sizes are HALF-sizes; quaternions are w x y z.

Every name (model, body, geoms, materials) carries a prefix, the session's name by default, so the file
can be included into a scene that has its own ``floor`` (every MuJoCo Menagerie scene) or attached with
``MjSpec.attach`` next to another scan's obstacles. The body has no joint: it is welded to the world.
The floor plane is optional (``floor=False`` when the host scene brings its own).
Written as text rather than with ``mujoco.MjSpec`` so that exporting does not need MuJoCo installed.
"""
from __future__ import annotations

from xml.sax.saxutils import quoteattr

import numpy as np

from ._common import checked, fmt, model_names, plane_pose, quat_xyzw, unique_names


def _pos_quat(T) -> str:
    T = np.asarray(T, dtype=float)
    q = quat_xyzw(T[:3, :3])
    return f'pos="{fmt(T[:3, 3])}" quat="{fmt([q[3], q[0], q[1], q[2]])}"'


def _geoms(scene, p: str, floor: bool) -> list[str]:
    """One `<geom .../>` line per obstacle; `p` prefixes names and materials."""
    obstacle = f'material="{p}obstacle"'
    geoms: list[str] = []
    for name, box in zip(unique_names(scene.boxes, "box"), scene.boxes):
        half = 0.5 * np.asarray(box.size, dtype=float)
        geoms.append(f'<geom name={quoteattr(p + name)} type="box" size="{fmt(half)}" '
                     f'{_pos_quat(box.T_world_box)} {obstacle}/>')
    for name, cyl in zip(unique_names(scene.cylinders, "cylinder"), scene.cylinders):
        geoms.append(f'<geom name={quoteattr(p + name)} type="cylinder" '
                     f'size="{fmt([cyl.radius, 0.5 * cyl.length])}" {_pos_quat(cyl.T_world_cyl)} {obstacle}/>')
    for name, sph in zip(unique_names(scene.spheres, "sphere"), scene.spheres):
        geoms.append(f'<geom name={quoteattr(p + name)} type="sphere" size="{fmt(sph.radius)}" '
                     f'pos="{fmt(sph.center)}" {obstacle}/>')
    for name, plane in zip(unique_names(scene.planes, "plane"), scene.planes if floor else []):
        point, R = plane_pose(plane.normal, plane.offset)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, point
        # plane size: x/y half extents for rendering, then grid spacing; collision is infinite anyway
        geoms.append(f'<geom name={quoteattr(p + name)} type="plane" size="10 10 0.1" {_pos_quat(T)} '
                     f'material="{p}floor"/>')
    return geoms


def export_mjcf(scene, name: str | None = None, floor: bool = True) -> str:
    """ObstacleScene -> MJCF XML text (box size = half edge lengths, cylinder size = radius, half length).

    name: prefix of every name in the file (`{name}_table_top`); None gives the plain names under the
    model name scanmap_obstacles. floor: include the scene's planes."""
    checked(scene)
    model, p = model_names(name)
    lines = [
        f"<!-- scanmap obstacles, frame {getattr(scene, 'frame', 'map')}: box sizes are half-sizes; "
        f"names prefixed {p or '(none)'}; floor {'included' if floor else 'left out'} -->",
        f"<mujoco model={quoteattr(model)}>",
        "  <asset>",
        f'    <material name="{p}obstacle" rgba="0.8 0.3 0.2 0.6"/>',
        f'    <material name="{p}floor" rgba="0.5 0.5 0.5 1"/>',
        "  </asset>",
        "  <worldbody>",
        f'    <body name="{p}obstacles">',
        *[f"      {g}" for g in _geoms(scene, p, floor)],
        "    </body>",
        "  </worldbody>",
        "</mujoco>",
        "",
    ]
    return "\n".join(lines)
