"""Base stations: pose in the tracking world and per-axis factory calibration.

Calibration is kept as a (2, 7) float array, one row per sweep axis, columns in CAL_FIELDS order.
libsurvive stores base-station state in a JSON-like config file (unquoted top level, no commas
between blocks); `parse_libsurvive_config` reads it.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from scanmap.errors import ScanmapError
from scanmap.safeio import MAX_COORD_M, loads_json, read_text

CAL_FIELDS = ("phase", "tilt", "curve", "gibpha", "gibmag", "ogeephase", "ogeemag")
_JSON_KEYS = ("fcalphase", "fcaltilt", "fcalcurve", "fcalgibpha", "fcalgibmag",
              "fcalogeephase", "fcalogeemag")


@dataclass
class BaseStation:
    """One base station. `T_world_lh` maps points in the station frame (looks along -z) to world."""
    index: int
    channel: int                      # LH2: mode/channel (0..15); LH1: the station index
    id: int = 0
    T_world_lh: np.ndarray | None = None
    cal: np.ndarray = field(default_factory=lambda: np.zeros((2, 7)))
    gen: int = 2
    extra: dict = field(default_factory=dict)

    @property
    def T_lh_world(self) -> np.ndarray:
        from scanmap.geometry import invert
        return invert(self.T_world_lh)


def pose7_to_T(values) -> np.ndarray:
    """libsurvive pose `x y z qw qx qy qz` -> (4,4)."""
    from scanmap.geometry import T_from_pose7
    v = np.asarray(values, dtype=float)
    q = v[3:7]
    if v.shape != (7,) or not np.all(np.isfinite(v)) or np.abs(q).max() < 1e-9 or np.abs(v[:3]).max() > MAX_COORD_M:
        raise ScanmapError(f"bad pose (x y z qw qx qy qz): {list(values)[:8]}")
    return T_from_pose7(v[:3], np.array([q[1], q[2], q[3], q[0]]))


def parse_libsurvive_config(text: str) -> dict:
    """Parse libsurvive's config format (a JSON object body without braces or separators)."""
    body = text.strip()
    if not body.startswith("{"):
        body = "{" + body + "}"
    # a missing comma between `"x":"y"` or `}` and the next `"key":` at line start
    body = re.sub(r'(["}\]0-9])\s*\n\s*"', r'\1,\n"', body)
    body = re.sub(r",\s*([}\]])", r"\1", body)
    return loads_json(body, "libsurvive config", expect=dict)


def basestations_from_config(cfg: dict, gen: int | None = None) -> list[BaseStation]:
    """BaseStation list from a parsed libsurvive config (keys `lighthouse0`, `lighthouse1`, ...)."""
    out = []
    for key in sorted(k for k in cfg if re.fullmatch(r"lighthouse\d+", k)):
        d = cfg[key]
        if not isinstance(d, dict):
            continue
        cal = np.zeros((2, 7))
        for j, jk in enumerate(_JSON_KEYS):
            if jk in d:
                cal[:, j] = [float(x) for x in d[jk][:2]]
        T = None
        if "pose" in d and d.get("PositionSet", "1") != "0":
            T = pose7_to_T([float(x) for x in d["pose"]])
        mode = int(d.get("mode", d.get("index", 0)))
        g = gen if gen is not None else (1 if np.allclose(cal[:, 5:], 0) else 2)
        out.append(BaseStation(index=int(d.get("index", key[10:])), channel=mode if g == 2 else int(d.get("index", 0)),
                               id=int(d.get("id", 0)) & 0xFFFFFFFF, T_world_lh=T, cal=cal, gen=g,
                               extra={k: v for k, v in d.items() if k not in _JSON_KEYS}))
    return out


def load_basestations(path: str | Path, gen: int | None = None) -> list[BaseStation]:
    """Base stations from a libsurvive `.json` config beside a recording."""
    p = Path(path)
    text = read_text(p, f"calibration {p}")
    try:
        return basestations_from_config(parse_libsurvive_config(text), gen)
    except ScanmapError as e:
        raise ScanmapError(f"calibration {p}: {e}") from None
    except (TypeError, ValueError, OverflowError, IndexError, AttributeError) as e:
        raise ScanmapError(f"calibration {p} has a malformed value: {str(e)[:120]}") from None
