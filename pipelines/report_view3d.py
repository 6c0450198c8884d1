"""The report's interactive 3D view: decimated map, boxes and camera path in the floor frame, drawn with
three.js (r149, vendored in ``assets/``, MIT) inlined in the page, so it works without a network.

Why three.js and not plotly (which drew this view until session 5): on software WebGL (SwiftShader:
headless Chromium, a VM, a browser without a GPU) plotly's gl3d scene held the page for 2.5 s before its
first frame even for two points; this view needs four shader programs and draws in about half a second.
Arrays travel as base64 float32 / uint8; colours are computed here with matplotlib's colormaps (those of
the pictures), and the colour bars are CSS gradients of the same maps.
"""
from __future__ import annotations

import base64
import functools
import json
import re
from pathlib import Path

import numpy as np

ASSETS = Path(__file__).with_name("assets")
THREE_JS = ASSETS / "three.min.js"             # three.js r149 UMD build (window.THREE)
ORBIT_JS = ASSETS / "OrbitControls.js"         # r149 examples/jsm/controls: an ES module importing 'three'
VIEW_JS = ASSETS / "view3d.js"                 # ours: builds the scene from the page's data
_EDGES = np.array([(0, 1), (0, 2), (1, 3), (2, 3), (4, 5), (4, 6), (5, 7), (6, 7), (0, 4), (1, 5), (2, 6), (3, 7)])
# the 12 triangles of a box over Box.corners()' order (x, y, z each -/+ with z fastest)
_FACES = np.array([(0, 1, 3), (0, 3, 2), (4, 6, 7), (4, 7, 5), (0, 4, 5), (0, 5, 1),
                   (2, 3, 7), (2, 7, 6), (0, 2, 6), (0, 6, 4), (1, 5, 7), (1, 7, 3)])
DIV_ID = "view3d"


def decimate(points: np.ndarray, target: int) -> np.ndarray:
    """Indices of at most `target` points, one per cell of a grid just coarse enough to keep them under
    it (even coverage: a dense wall does not crowd out a sparse table)."""
    n = len(points)
    if n <= target:
        return np.arange(n)
    rel = points - points.min(axis=0)
    cell = float(np.ptp(points, axis=0).max()) / 1000 or 1.0
    while True:
        keys = np.floor(rel / cell).astype(np.int64)   # < 1000 cells per axis once cell has grown
        _, first = np.unique((keys[:, 0] << 42) | (keys[:, 1] << 21) | keys[:, 2], return_index=True)
        if len(first) <= target:
            return np.sort(first)
        # a map is mostly surfaces: the cell count falls with the square of the cell size
        cell *= max(1.05, np.sqrt(len(first) / target))


def _b64(a: np.ndarray, dtype) -> str:
    return base64.b64encode(np.ascontiguousarray(a, dtype=dtype).tobytes()).decode("ascii")


def _colours(values: np.ndarray, cmap: str, vmin: float, vmax: float) -> np.ndarray:
    """(n, 3) uint8 RGB of `values` on matplotlib's `cmap` over [vmin, vmax]."""
    import matplotlib

    t = np.clip((np.asarray(values, float) - vmin) / max(vmax - vmin, 1e-9), 0.0, 1.0)
    return (matplotlib.colormaps[cmap](np.nan_to_num(t))[:, :3] * 255).round().astype(np.uint8)


def _colour_bar(cmap: str, title: str, vmin: float, vmax: float) -> dict:
    stops = _colours(np.linspace(0, 1, 11), cmap, 0.0, 1.0)
    return {"title": title, "min": float(vmin), "max": float(vmax),
            "css": "linear-gradient(to top, " + ", ".join(f"rgb({r},{g},{b})" for r, g, b in stops) + ")"}


def view3d_data(view, max_points: int = 30_000) -> dict:
    """The view's arrays and labels, JSON-ready: points (decimated) coloured by height, box corners with
    their names and sizes, the camera path coloured by its correction."""
    keep = decimate(view.points_F, max_points)
    P = np.asarray(view.points_F, float)[keep]
    z0, z1 = (float(P[:, 2].min()), float(P[:, 2].max())) if len(P) else (0.0, 1.0)
    C = np.array(view.boxes_F, dtype=np.float32).reshape(-1, 8, 3)
    cams = np.asarray(view.cams_F, float).reshape(-1, 3)
    corr = np.nan_to_num(np.asarray(view.corr_mm, float))
    cmax = max(1.0, float(corr.max())) if len(corr) else 1.0
    t = np.asarray(view.cam_t, float)
    return {
        "points": _b64(P, np.float32), "point_rgb": _b64(_colours(P[:, 2], "viridis", z0, z1), np.uint8),
        "n_points": int(len(P)), "n_map": int(len(view.points_F)),
        "boxes": _b64(C, np.float32), "n_boxes": int(len(C)),
        "box_text": [f"{b.name}: {b.size[0]:.2f} x {b.size[1]:.2f} x {b.size[2]:.2f} m" for b in view.boxes],
        "edges": _EDGES.tolist(), "faces": _FACES.tolist(),
        "cams": _b64(cams, np.float32), "cam_rgb": _b64(_colours(corr, "plasma", 0.0, cmax), np.uint8),
        "cam_text": [f"t = {s:.2f} s, correction {m:.1f} mm" for s, m in zip(t - (t[0] if len(t) else 0), corr)],
        "bars": [_colour_bar("viridis", "map height [m]", z0, z1),
                 _colour_bar("plasma", "camera correction [mm]", 0.0, cmax)],
    }


@functools.lru_cache(maxsize=1)
def _scripts() -> str:
    """three.js as a classic script (window.THREE), and an import map under which OrbitControls' own
    ``import {...} from 'three'`` resolves to a module re-exporting those names from window.THREE."""
    orbit = ORBIT_JS.read_text(encoding="utf-8")
    m = re.search(r"import\s*\{([^}]*)\}\s*from\s*'three';", orbit)
    if m is None:
        raise RuntimeError(f"{ORBIT_JS} does not import from 'three' as expected")
    names = [n.strip() for n in m.group(1).split(",") if n.strip()]
    shim = "const T = window.THREE;\n" + "".join(f"export const {n} = T.{n};\n" for n in names)

    def url(js: str) -> str:
        return "data:text/javascript;base64," + base64.b64encode(js.encode("utf-8")).decode("ascii")

    imports = {"three": url(shim), "scanmap-orbit": url(orbit)}
    return (f'<script>{THREE_JS.read_text(encoding="utf-8")}</script>\n'
            f'<script type="importmap">{json.dumps({"imports": imports})}</script>\n')


_STYLE = """<style>
#view3d { position: relative; width: 100%; height: 720px; border: 1px solid #ddd; background: #fff; }
#view3d .v3-legend { position: absolute; left: 8px; top: 8px; font: 12px sans-serif; background: #fffc;
  padding: 4px 8px; }
#view3d .v3-bars { position: absolute; right: 8px; top: 8px; font: 12px sans-serif; display: flex; gap: 14px; }
#view3d .v3-bar { display: flex; flex-direction: column; align-items: center; }
#view3d .v3-bar div.g { width: 14px; height: 200px; border: 1px solid #999; }
#view3d .v3-tip { position: absolute; pointer-events: none; font: 12px sans-serif; background: #fffe;
  border: 1px solid #999; padding: 2px 6px; display: none; }
</style>"""


def view3d_div(view, max_points: int = 30_000) -> str:
    """HTML of the 3D view: three.js inlined, a div, the view's data and the script that draws it
    (``assets/view3d.js``). The div gets ``data-rendered="webgl"`` and ``data-render-ms`` once drawn,
    or ``data-rendered="no-webgl"`` with a notice when the browser has no WebGL."""
    data = json.dumps(view3d_data(view, max_points)).replace("</", "<\\/")
    return (_STYLE + _scripts() + f'<div id="{DIV_ID}"></div>\n'
            f'<script type="application/json" id="{DIV_ID}-data">{data}</script>\n'
            f'<script type="module">\n{VIEW_JS.read_text(encoding="utf-8")}\n</script>\n')
