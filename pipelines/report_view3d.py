"""The report's interactive 3D view: decimated map, boxes and camera path in the floor frame, as a
plotly div with plotly.js embedded (the page works without a network). Arrays go in as float32 numpy
so plotly writes them as compact typed arrays.

plotly.js is the gl3d partial bundle vendored in ``assets/`` (npm ``plotly.js-gl3d-dist-min``, MIT,
scatter3d and mesh3d among its traces): 1.75 MB where the plotly package's full bundle is 4.8 MB, and
the browser parses and compiles only that (less page weight, a faster first draw). It is used only when
its version is the plotly.js the installed plotly package writes figures for; otherwise the full bundle.
"""
from __future__ import annotations

import functools
import re
from pathlib import Path

import numpy as np

GL3D_BUNDLE = Path(__file__).with_name("assets") / "plotly-gl3d.min.js"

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


def _box_traces(go, boxes, boxes_F: list) -> list:
    if not boxes_F:
        return []
    C = np.array(boxes_F, dtype=np.float32)           # (k, 8, 3)
    k = len(C)
    faces = (_FACES[None] + 8 * np.arange(k)[:, None, None]).reshape(-1, 3)
    V = C.reshape(-1, 3)
    mesh = go.Mesh3d(x=V[:, 0], y=V[:, 1], z=V[:, 2], i=faces[:, 0], j=faces[:, 1], k=faces[:, 2],
                     color="firebrick", opacity=0.18, name="boxes", hoverinfo="skip", showlegend=True,
                     flatshading=True)
    seg = C[:, _EDGES]                                  # (k, 12, 2, 3)
    gap = np.full((k, 12, 1, 3), np.nan, np.float32)
    L = np.concatenate([seg, gap], axis=2).reshape(-1, 3)
    lines = go.Scatter3d(x=L[:, 0], y=L[:, 1], z=L[:, 2], mode="lines", line=dict(color="firebrick", width=2),
                         name="box edges", hoverinfo="skip", showlegend=False)
    centres = C.mean(axis=1)
    text = [f"{b.name}<br>{b.size[0]:.2f} x {b.size[1]:.2f} x {b.size[2]:.2f} m" for b in boxes]
    labels = go.Scatter3d(x=centres[:, 0], y=centres[:, 1], z=centres[:, 2], mode="markers", text=text,
                          hoverinfo="text", marker=dict(size=2, color="firebrick"), name="box centres")
    return [mesh, lines, labels]


def view3d_figure(view, max_points: int = 30_000):
    import plotly.graph_objects as go

    keep = decimate(view.points_F, max_points)
    P = view.points_F[keep].astype(np.float32)
    traces = [go.Scatter3d(
        x=P[:, 0], y=P[:, 1], z=P[:, 2], mode="markers", name=f"map ({len(P):,} of {len(view.points_F):,} points)",
        hoverinfo="skip", marker=dict(size=1.5, color=P[:, 2], colorscale="Viridis",
                                      colorbar=dict(title=dict(text="map height [m]"), x=1.0, len=0.45, y=0.75)))]
    traces += _box_traces(go, view.boxes, view.boxes_F)
    if len(view.cams_F):
        c = view.cams_F.astype(np.float32)
        traces.append(go.Scatter3d(
            x=c[:, 0], y=c[:, 1], z=c[:, 2], mode="lines+markers", name="camera path",
            text=[f"t = {t:.2f} s, correction {m:.1f} mm" for t, m in zip(view.cam_t - view.cam_t[0], view.corr_mm)],
            hoverinfo="text", line=dict(color="gray", width=2),
            marker=dict(size=3, color=view.corr_mm.astype(np.float32), colorscale="Plasma", cmin=0,
                        cmax=max(1.0, float(np.nanmax(view.corr_mm))) if len(view.corr_mm) else 1.0,
                        colorbar=dict(title=dict(text="camera correction [mm]"), x=1.0, len=0.45, y=0.25))))
    fig = go.Figure(traces)
    fig.update_layout(height=720, margin=dict(l=0, r=0, t=30, b=0), legend=dict(x=0, y=1),
                      scene=dict(aspectmode="data", xaxis_title="x [m]", yaxis_title="y [m]", zaxis_title="z [m]"),
                      title=dict(text="floor frame: z up from the fitted floor", font=dict(size=13)))
    return fig


# runs after Plotly.newPlot resolves: marks the div so a headless browser (and the test) can tell a
# drawn WebGL scene from plotly's "WebGL is not supported" fallback, with the time it took
_MARK_RENDERED = ("var el = document.getElementById('{plot_id}');"
                  "el.dataset.renderMs = Math.round(performance.now());"
                  "el.dataset.rendered = el.querySelector('.gl-container canvas') ? 'webgl' : 'no-webgl';")


def bundle_version(js_head: str) -> str | None:
    """The version in a plotly.js bundle's banner (``* plotly.js (gl3d - minified) v4.1.1``), or None."""
    m = re.search(r"plotly\.js(?: \([^)]*\))? v(\d+\.\d+\.\d+)", js_head)
    return m.group(1) if m else None


@functools.lru_cache(maxsize=1)
def plotly_script() -> str:
    """``<script>`` elements defining ``window.Plotly``: the vendored gl3d bundle when its version is the
    one the plotly package targets, else the package's full bundle."""
    from plotly.offline import get_plotlyjs, get_plotlyjs_version

    js = None
    if GL3D_BUNDLE.is_file():
        head = GL3D_BUNDLE.read_text(encoding="utf-8", errors="replace")
        if bundle_version(head[:300]) == get_plotlyjs_version():
            js = head
    # plotly's own inline form: MathJax off the network, then the bundle
    return ('<script type="text/javascript">window.PlotlyConfig = {MathJaxConfig: \'local\'};</script>\n'
            f'<script type="text/javascript">{js or get_plotlyjs()}</script>')


def view3d_div(view, max_points: int = 30_000) -> str:
    """HTML of the 3D view: plotly.js inlined (1.75 MB, see the module's note), a div and the figure's data."""
    fig = view3d_figure(view, max_points)
    return plotly_script() + fig.to_html(full_html=False, include_plotlyjs=False, div_id=DIV_ID,
                                         post_script=_MARK_RENDERED, config={"displaylogo": False, "responsive": True})
