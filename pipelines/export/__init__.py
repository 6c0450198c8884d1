"""Planner exporters: one module per format, each `export_x(scene: ObstacleScene) -> str`.

`EXPORTERS` maps a format name to (exporter, file name); `write_exports` writes a folder.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Callable, Iterable

from scanmap.errors import ScanmapError

from .json import export_json
from .mjcf import export_mjcf
from .moveit import export_moveit
from .sdf import export_sdf
from .urdf import export_urdf

EXPORTERS: dict[str, Callable] = {
    "sdf": export_sdf,
    "urdf": export_urdf,
    "mjcf": export_mjcf,
    "moveit": export_moveit,
    "json": export_json,
}

FILENAMES: dict[str, str] = {
    "sdf": "obstacles.sdf",
    "urdf": "obstacles.urdf",
    "mjcf": "obstacles.xml",
    "moveit": "obstacles.scene",
    "json": "obstacles.json",
}


def export(scene, fmt: str, name: str | None = None, floor: bool = True) -> str:
    """Text of `scene` in format `fmt` (one of EXPORTERS).

    name: the model's name and the prefix of the names in every format (MuJoCo scenes and MoveIt
    planning scenes share one namespace; `_common.model_names`); floor: MJCF includes the scene's planes
    (False when the host scene brings its own floor)."""
    try:
        fn = EXPORTERS[fmt]
    except KeyError:
        raise ScanmapError(f"unknown export format {fmt!r} (known: {', '.join(EXPORTERS)})") from None
    return fn(scene, name=name, floor=floor) if fmt == "mjcf" else fn(scene, name=name)


def write_exports(scene, folder, formats: Iterable[str] | None = None, name: str | None = None,
                  floor: bool = True) -> dict[str, Path]:
    """Write `scene` into `folder` in every format (or `formats`); returns {format: path}.
    name, floor: as in `export`.

    Every text is produced before anything is written, so a bad scene leaves no half-written folder;
    each file is written to a temporary name and renamed (atomic on POSIX).
    """
    formats = list(EXPORTERS) if formats is None else list(formats)
    texts = {f: export(scene, f, name, floor) for f in formats}
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    out: dict[str, Path] = {}
    for f, text in texts.items():
        path = folder / FILENAMES[f]
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(text)
        os.replace(tmp, path)
        out[f] = path
    return out


__all__ = ["EXPORTERS", "FILENAMES", "export", "write_exports", "export_sdf", "export_urdf",
           "export_mjcf", "export_moveit", "export_json"]
