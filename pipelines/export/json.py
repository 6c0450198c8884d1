"""obstacles.json export: ObstacleScene.to_dict() as indented JSON (the format the core reads back).

The box names stay the scan's own (report.json's box table joins on them); `model` and `prefix` say
which names the planner files carry (`model_names`): a box `table_0` is `{prefix}table_0` there.

Numbers are written to 10 significant digits (0.1 nm on a 1 m coordinate): numpy's SIMD sums depend on
the arrays' memory alignment, so the same scan rebuilt in another process differs in the last bits of a
float; rounded, the file is byte-identical (the other exports round too)."""
from __future__ import annotations

import json as _json

from ._common import checked, model_names


def _rounded(value, digits: int = 10):
    """`value` (nested dicts and lists of JSON values) with every float to `digits` significant digits."""
    if isinstance(value, float):
        return float(f"{value:.{digits}g}")
    if isinstance(value, dict):
        return {k: _rounded(v, digits) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_rounded(v, digits) for v in value]
    return value


def export_json(scene, name: str | None = None) -> str:
    checked(scene)
    model, prefix = model_names(name)
    return _json.dumps(_rounded({**scene.to_dict(), "model": model, "prefix": prefix}), indent=2) + "\n"
