"""The simulator's scene families, drawn per seed: "classic" (scene.py) and "clutter" (scene_clutter.py),
or "mixed" (either, by the seed). Both build on scene.py's parts and meshes; this module only picks."""
from __future__ import annotations

import numpy as np

from devices.simulator.scene import Scene, make_classic_scene
from devices.simulator.scene_clutter import make_clutter_scene

SCENE_FAMILIES = ("classic", "clutter", "mixed")


def scene_family(seed: int, family: str) -> str:
    """The family a seed's cell is drawn from: `family` itself, or for "mixed" classic or clutter
    (even odds, drawn from the seed)."""
    if family not in SCENE_FAMILIES:
        from scanmap.errors import ScanmapError
        raise ScanmapError(f"scene family must be one of {', '.join(SCENE_FAMILIES)}, got {str(family)[:40]!r}")
    if family == "mixed":
        return ("classic", "clutter")[int(np.random.default_rng([seed, 111]).integers(2))]
    return family


def make_scene(seed: int, n_obstacles: int | None = None, robot: bool = False, family: str = "classic") -> Scene:
    """A random cell of the scene family `family` (classic, clutter, mixed): obstacles near the origin,
    fence walls around, floor at z = 0; with `robot`, a robot arm among them (its own label, not an
    obstacle: the map must lose it)."""
    if scene_family(seed, family) == "clutter":
        return make_clutter_scene(seed, n_obstacles, robot)
    return make_classic_scene(seed, n_obstacles, robot)
