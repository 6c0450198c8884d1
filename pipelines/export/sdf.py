"""SDF 1.9 export: one static model, one link, a collision and a matching visual per obstacle.

Names follow the MJCF's (`model_names`): with a name the model is called `{name}`, its link
`{name}_obstacles` and each element `{name}_{box}_collision` / `_visual`, so a world can hold two
scans' models and a plugin reporting contacts names the same objects as MuJoCo and MoveIt do."""
from __future__ import annotations

from xml.sax.saxutils import quoteattr

import numpy as np

from ._common import checked, fmt, model_names, plane_pose, rpy, unique_names


def _pose(T) -> str:
    T = np.asarray(T, dtype=float)
    return f"<pose>{fmt(T[:3, 3])} {fmt(rpy(T[:3, :3]))}</pose>"


def _element(kind: str, name: str, pose: str, geometry: str, material: str) -> list[str]:
    lines = [f"      <{kind} name={quoteattr(name + '_' + kind)}>", f"        {pose}",
             f"        <geometry>{geometry}</geometry>"]
    if kind == "visual":
        lines.append(f"        {material}")
    lines.append(f"      </{kind}>")
    return lines


def export_sdf(scene, name: str | None = None) -> str:
    """ObstacleScene -> SDF 1.9 XML text (poses in metres and radians, box sizes = full edge lengths).

    name: the model's name and the prefix of its link and elements (None: scanmap_obstacles, no prefix)."""
    checked(scene)
    model, p = model_names(name)
    box_mat = "<material><ambient>0.8 0.3 0.2 0.6</ambient><diffuse>0.8 0.3 0.2 0.6</diffuse></material>"
    floor_mat = "<material><ambient>0.5 0.5 0.5 1</ambient><diffuse>0.5 0.5 0.5 1</diffuse></material>"
    body: list[str] = []
    for obj, box in zip(unique_names(scene.boxes, "box"), scene.boxes):
        geom = f"<box><size>{fmt(box.size)}</size></box>"
        for kind in ("collision", "visual"):
            body += _element(kind, p + obj, _pose(box.T_world_box), geom, box_mat)
    for obj, cyl in zip(unique_names(scene.cylinders, "cylinder"), scene.cylinders):
        geom = f"<cylinder><radius>{fmt(cyl.radius)}</radius><length>{fmt(cyl.length)}</length></cylinder>"
        for kind in ("collision", "visual"):
            body += _element(kind, p + obj, _pose(cyl.T_world_cyl), geom, box_mat)
    for obj, sph in zip(unique_names(scene.spheres, "sphere"), scene.spheres):
        T = np.eye(4)
        T[:3, 3] = np.asarray(sph.center, dtype=float)
        geom = f"<sphere><radius>{fmt(sph.radius)}</radius></sphere>"
        for kind in ("collision", "visual"):
            body += _element(kind, p + obj, _pose(T), geom, box_mat)
    for obj, plane in zip(unique_names(scene.planes, "plane"), scene.planes):
        point, _ = plane_pose(plane.normal, plane.offset)
        n = np.asarray(plane.normal, dtype=float)
        n = n / np.linalg.norm(n)
        T = np.eye(4)
        T[:3, 3] = point
        geom = f"<plane><normal>{fmt(n)}</normal><size>20 20</size></plane>"
        for kind in ("collision", "visual"):
            body += _element(kind, p + obj, _pose(T), geom, floor_mat)
    frame = getattr(scene, "frame", "map")
    lines = [
        '<?xml version="1.0"?>',
        f"<!-- scanmap obstacles, frame {frame}: boxes are conservative collision volumes -->",
        '<sdf version="1.9">',
        f"  <model name={quoteattr(model)}>",
        "    <static>true</static>",
        f"    <link name={quoteattr(p + 'obstacles')}>",
        *body,
        "    </link>",
        "  </model>",
        "</sdf>",
        "",
    ]
    return "\n".join(lines)
