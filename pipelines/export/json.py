"""obstacles.json export: ObstacleScene.to_dict() as indented JSON (the format the core reads back)."""
from __future__ import annotations

import json as _json

from ._common import checked


def export_json(scene) -> str:
    checked(scene)
    return _json.dumps(scene.to_dict(), indent=2) + "\n"
