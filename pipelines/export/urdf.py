"""URDF export: a static world for Gazebo and PyBullet.

Link structure: ``world`` (no inertial: the root every URDF consumer treats as fixed) -> fixed joint ->
``obstacles``, the one link that carries every obstacle as a collision and a matching visual.
Consumers need more than the geometry to keep it still:
- Gazebo (sdformat's URDF parser) drops a link without ``<inertial>`` ("a model must have at least
  one link"), so ``obstacles`` carries the inertia of its boxes at a nominal mass; the fixed joint to
  ``world`` pins the model and ``<gazebo><static>`` marks it static.
- PyBullet treats a root link without mass as fixed, so ``loadURDF`` keeps it in place without
  ``useFixedBase``.
URDF has no plane primitive, so planes (the floor) are left out; they are in obstacles.json / SDF / MJCF.
Names follow the MJCF's (`model_names`): robot `{name}`, link `{name}_obstacles`, joint, material and
elements prefixed the same way; only the root keeps the name ``world`` that consumers treat as fixed.
"""
from __future__ import annotations

from xml.sax.saxutils import quoteattr

import numpy as np

from ._common import checked, fmt, model_names, rpy, unique_names

NOMINAL_MASS_KG = 1.0  # static: the mass only has to be positive; the inertia is that of the boxes at this mass


def _origin(T) -> str:
    T = np.asarray(T, dtype=float)
    return f'<origin xyz="{fmt(T[:3, 3])}" rpy="{fmt(rpy(T[:3, :3]))}"/>'


def solid_inertia(poses: np.ndarray, sizes: np.ndarray, mass: float):
    """Centre of mass (3,) and inertia (3, 3) about it of solid boxes of one density weighing `mass`.

    poses (n, 4, 4) T_world_box, sizes (n, 3) full edge lengths. With no boxes: a point mass at the origin
    with a small isotropic inertia (still a valid inertial for consumers that require one)."""
    if len(sizes) == 0:
        return np.zeros(3), np.eye(3) * 1e-3 * mass
    vol = np.prod(sizes, axis=1)
    m = mass * vol / vol.sum()
    com = (m[:, None] * poses[:, :3, 3]).sum(axis=0) / mass
    s2 = sizes ** 2
    I_box = (m[:, None] / 12.0) * np.stack([s2[:, 1] + s2[:, 2], s2[:, 0] + s2[:, 2], s2[:, 0] + s2[:, 1]], axis=1)
    R = poses[:, :3, :3]
    I_rot = np.einsum("nij,nj,nkj->nik", R, I_box, R)
    d = poses[:, :3, 3] - com
    I_shift = m[:, None, None] * (np.einsum("ni,ni->n", d, d)[:, None, None] * np.eye(3) - np.einsum("ni,nj->nij", d, d))
    inertia = (I_rot + I_shift).sum(axis=0)
    return com, 0.5 * (inertia + inertia.T)


def _inertial(scene) -> list[str]:
    poses = np.array([b.T_world_box for b in scene.boxes]).reshape(-1, 4, 4)
    sizes = np.array([b.size for b in scene.boxes]).reshape(-1, 3)
    com, I = solid_inertia(poses, sizes, NOMINAL_MASS_KG)
    I = I + np.eye(3) * 1e-9  # a single thin box: keep the matrix positive definite after rounding
    return ["    <inertial>", f'      <origin xyz="{fmt(com)}" rpy="0 0 0"/>',
            f'      <mass value="{fmt(NOMINAL_MASS_KG)}"/>',
            f'      <inertia ixx="{I[0, 0]:.9g}" ixy="{I[0, 1]:.9g}" ixz="{I[0, 2]:.9g}" '
            f'iyy="{I[1, 1]:.9g}" iyz="{I[1, 2]:.9g}" izz="{I[2, 2]:.9g}"/>', "    </inertial>"]


def export_urdf(scene, name: str | None = None) -> str:
    """ObstacleScene -> URDF XML text (box sizes = full edge lengths).

    name: the robot's name and the prefix of the other names (None: scanmap_obstacles, no prefix)."""
    checked(scene)
    model, p = model_names(name)
    items: list[tuple[str, str, str]] = []
    for obj, box in zip(unique_names(scene.boxes, "box"), scene.boxes):
        items.append((p + obj, _origin(box.T_world_box), f'<box size="{fmt(box.size)}"/>'))
    for obj, cyl in zip(unique_names(scene.cylinders, "cylinder"), scene.cylinders):
        items.append((p + obj, _origin(cyl.T_world_cyl),
                      f'<cylinder radius="{fmt(cyl.radius)}" length="{fmt(cyl.length)}"/>'))
    for obj, sph in zip(unique_names(scene.spheres, "sphere"), scene.spheres):
        T = np.eye(4)
        T[:3, 3] = np.asarray(sph.center, dtype=float)
        items.append((p + obj, _origin(T), f'<sphere radius="{fmt(sph.radius)}"/>'))
    lines = [
        '<?xml version="1.0"?>',
        f"<!-- scanmap obstacles, frame {getattr(scene, 'frame', 'map')}; planes omitted (no URDF primitive);"
        f" a static world: link 'world' is fixed, '{p}obstacles' is welded to it -->",
        f"<robot name={quoteattr(model)}>",
        f'  <material name="{p}obstacle"><color rgba="0.8 0.3 0.2 0.6"/></material>',
        '  <link name="world"/>',
        f'  <joint name="{p}world_to_obstacles" type="fixed">',
        '    <parent link="world"/>', f'    <child link="{p}obstacles"/>', '    <origin xyz="0 0 0" rpy="0 0 0"/>',
        "  </joint>",
        f'  <link name="{p}obstacles">',
        *_inertial(scene),
    ]
    for obj, origin, geom in items:
        lines += [f"    <collision name={quoteattr(obj)}>", f"      {origin}",
                  f"      <geometry>{geom}</geometry>", "    </collision>",
                  f"    <visual name={quoteattr(obj)}>", f"      {origin}",
                  f"      <geometry>{geom}</geometry>", f'      <material name="{p}obstacle"/>', "    </visual>"]
    lines += ["  </link>", "  <gazebo>", "    <static>true</static>", "  </gazebo>", "</robot>", ""]
    return "\n".join(lines)
