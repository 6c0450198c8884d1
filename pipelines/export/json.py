"""obstacles.json export: ObstacleScene.to_dict() as indented JSON (the format the core reads back).

The box names stay the scan's own (report.json's box table joins on them); `model` and `prefix` say
which names the planner files carry (`model_names`): a box `table_0` is `{prefix}table_0` there."""
from __future__ import annotations

import json as _json

from ._common import checked, model_names


def export_json(scene, name: str | None = None) -> str:
    checked(scene)
    model, prefix = model_names(name)
    return _json.dumps({**scene.to_dict(), "model": model, "prefix": prefix}, indent=2) + "\n"
