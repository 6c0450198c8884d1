"""The report's pictures (matplotlib, Agg): equal-aspect top and side views of the map in the floor
frame with the boxes outlined thin (the largest named) and the camera path, and the registration
corrections over time. Each picture comes with a caption saying what it shows."""
from __future__ import annotations

from pathlib import Path

import numpy as np

AXES = "xyz"
LABELLED_BOXES = 8  # largest boxes named in the pictures


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def hull2d(p: np.ndarray) -> np.ndarray:
    """Convex hull (k, 2) of a few points (n, 2), counter-clockwise (Andrew's monotone chain; qhull
    warns on the degenerate silhouettes of boxes seen edge-on)."""
    pts = sorted(set(map(tuple, np.round(p, 9))))
    if len(pts) <= 2:
        return np.array(pts)

    def half(seq):
        h: list = []
        for q in seq:
            while len(h) >= 2 and (h[-1][0] - h[-2][0]) * (q[1] - h[-2][1]) - (h[-1][1] - h[-2][1]) * (q[0] - h[-2][0]) <= 0:
                h.pop()
            h.append(q)
        return h[:-1]

    return np.array(half(pts) + half(pts[::-1]))


def _outlines(boxes_F: list, a: int, b: int) -> list[np.ndarray]:
    """Silhouette polygon of each box projected onto axes (a, b)."""
    return [hull2d(corners[:, [a, b]]) for corners in boxes_F]


def _figsize(view, a: int, b: int) -> tuple[float, float]:
    """A figure whose plot area has the aspect of what it draws (no squeezed strips), 10 in wide."""
    parts = [p[:, [a, b]] for p in (view.points_F, view.cams_F) if len(p)]
    ext = np.ptp(np.concatenate(parts), axis=0) if parts else np.ones(2)
    ratio = float(np.clip(ext[1] / max(ext[0], 1e-6), 0.3, 1.3))
    return 10.0, 1.55 + 7.7 * ratio  # plot area 7.7 in wide; the rest: labels and colour bars


def raster(P2: np.ndarray, values: np.ndarray, cell: float, keep: str = "max"):
    """Points (n, 2) with values (n,) -> (grid (h, w) float with NaN where empty, extent for imshow):
    each cell shows the largest (keep="max") or smallest ("min") value that fell into it. A raster
    costs the same for any number of points and never hides a table top under floor points."""
    lo = P2.min(axis=0) - cell
    ij = np.floor((P2 - lo) / cell).astype(np.int64)
    w, h = ij.max(axis=0) + 2
    order = np.argsort(values if keep == "max" else -values, kind="stable")  # the last write wins
    grid = np.full((h, w), np.nan)
    grid[ij[order, 1], ij[order, 0]] = values[order]
    return grid, (lo[0], lo[0] + w * cell, lo[1], lo[1] + h * cell)


def _view(out: Path, view, name: str, a: int, b: int, max_pixels: int) -> dict:
    from matplotlib.collections import PolyCollection

    plt = _plt()
    P = view.points_F
    c_axis = 2 if name == "top" else 3 - a - b   # top: height; side: the axis into the picture
    w, h = _figsize(view, a, b)
    fig = plt.figure(figsize=(w, h), dpi=100)
    # fixed layout (inches): a layout engine costs a second a picture measuring text
    ax = fig.add_axes([0.8 / w, 1.35 / h, (w - 2.3) / w, (h - 1.55) / h])
    cax_map = fig.add_axes([(w - 1.25) / w, 1.55 / h, 0.15 / w, (h - 1.95) / h])
    cax_cam = fig.add_axes([0.3, 0.5 / h, 0.4, 0.12 / h])
    if len(P):
        voxel = float(view.ply_comments.get("voxel_size", 0) or 0)
        cell = max(voxel, float(np.ptp(P[:, [a, b]], axis=0).max()) / max_pixels)
        grid, extent = raster(P[:, [a, b]], P[:, c_axis], cell, "max" if c_axis == 2 else "min")
        im = ax.imshow(grid, origin="lower", extent=extent, interpolation="nearest",
                       cmap="viridis" if name == "top" else "cividis")
        what = "height above floor" if c_axis == 2 else f"{AXES[c_axis]} of nearest point"
        fig.colorbar(im, cax=cax_map).set_label(f"map: {what} [m]", fontsize=9)
    else:
        cax_map.remove()
    outlines = _outlines(view.boxes_F, a, b)
    ax.add_collection(PolyCollection(outlines, facecolors="none", edgecolors="tab:red", linewidths=0.5, alpha=0.9))
    vol = np.array([np.prod(bx.size) for bx in view.boxes])
    for i in np.argsort(-vol)[:LABELLED_BOXES if name == "top" else LABELLED_BOXES // 2] if len(vol) else []:
        c = outlines[i].mean(axis=0)
        ax.annotate(view.boxes[i].name, c, fontsize=7, color="darkred", ha="center", va="center",
                    bbox=dict(boxstyle="round,pad=0.15", fc="white", ec="none", alpha=0.7))
    if len(view.cams_F):
        ax.plot(view.cams_F[:, a], view.cams_F[:, b], color="0.3", lw=0.6, zorder=3)
        cs = ax.scatter(view.cams_F[:, a], view.cams_F[:, b], c=view.corr_mm, cmap="plasma", s=14, zorder=4,
                        vmin=0, vmax=max(1.0, float(np.nanmax(view.corr_mm))) if len(view.corr_mm) else 1.0)
        fig.colorbar(cs, cax=cax_cam, orientation="horizontal",
                     label="cameras: pose correction by the registration [mm]")
        if view.flagged.any():
            ax.scatter(view.cams_F[view.flagged, a], view.cams_F[view.flagged, b], s=60, facecolors="none",
                       edgecolors="black", lw=0.8, zorder=5, label="frames the tracker check flagged")
            ax.legend(loc="upper right", fontsize=8)
    else:
        cax_cam.remove()
    ax.set_aspect("equal")
    ax.set_anchor("S")  # equal aspect leaves room: keep it above the plot, not between plot and colour bar
    ax.set_xlabel(f"{AXES[a]} [m]")
    ax.set_ylabel(f"{AXES[b]} [m]")
    fn = f"report_{name}.png"
    fig.savefig(out / fn)
    plt.close(fig)
    return {"file": fn, "caption": _caption(view, name, len(outlines))}


def _caption(view, name: str, boxes: int) -> str:
    title = {"top": "Top view, looking down on the floor", "side_x": "Side view along y (x-z plane)",
             "side_y": "Side view along x (y-z plane)"}[name]
    colour = ("by the height of its highest point above the floor" if name == "top"
              else "by how deep into the picture its nearest point lies")
    return (f"{title}, in the floor frame (z up from the fitted floor, origin on it), equal scale on both axes: "
            f"the {len(view.points_F):,} map points, each cell coloured {colour}; {boxes} collision boxes outlined "
            f"in red (the {min(boxes, LABELLED_BOXES if name == 'top' else LABELLED_BOXES // 2)} largest named); the camera path, each camera coloured by how far the "
            f"registration moved its tracker pose; circled: frames the tracker check flagged.")


def map_views(out: Path, view, max_pixels: int = 900) -> list[dict]:
    """Top and two side views -> [{"file", "caption"}] (max_pixels: raster cells along the longer side)."""
    return [_view(out, view, name, a, b, max_pixels)
            for name, (a, b) in (("top", (0, 1)), ("side_x", (0, 2)), ("side_y", (1, 2)))]


def corrections_plot(out: Path, frames: list[dict]) -> dict:
    """Registration correction per frame over time, tracker-check flags and rejected frames marked."""
    plt = _plt()
    t = np.array([f["t"] for f in frames], float)
    t = t - t[0]  # recordings stamp frames in epoch seconds: an axis offset of 1.3e9 helps nobody
    mm = np.array([f.get("correction_mm", 0.0) for f in frames], float)
    deg = np.array([f.get("correction_deg", 0.0) for f in frames], float)
    fig, axes = plt.subplots(2, 1, figsize=(10, 5), dpi=100, sharex=True)
    fig.subplots_adjust(left=0.08, right=0.98, top=0.97, bottom=0.1, hspace=0.08)
    axes[0].plot(t, mm, ".-", lw=0.8)
    axes[0].set_ylabel("correction [mm]")
    axes[1].plot(t, deg, ".-", lw=0.8, color="tab:orange")
    axes[1].set_ylabel("correction [deg]")
    axes[1].set_xlabel("t since the first frame [s]")
    # at least 1 mm / 0.05 deg tall: rounding noise of poses left alone is not drawn as a signal
    axes[0].set_ylim(0, max(1.0, 1.1 * float(np.nanmax(mm, initial=0))))
    axes[1].set_ylim(0, max(0.05, 1.1 * float(np.nanmax(deg, initial=0))))
    colours = {"invalid": "tab:red", "frozen": "tab:blue", "jump": "tab:green"}
    names = sorted({n for f in frames for n in f.get("flags", []) if n != "after_loss"})
    for name in names:
        mask = np.array([name in f.get("flags", []) for f in frames])
        for ax in axes:
            ax.scatter(t[mask], np.zeros(mask.sum()), marker="|", s=200, color=colours.get(name, "k"), label=name)
    rejected = np.array([f.get("status") == "rejected" for f in frames])
    if rejected.any():
        axes[0].scatter(t[rejected], np.zeros(rejected.sum()), marker="x", color="k", label="rejected")
    handles, labels = axes[0].get_legend_handles_labels()
    if labels:
        uniq = dict(zip(labels, handles))
        axes[0].legend(uniq.values(), uniq.keys(), fontsize=8, loc="upper right")
    fn = "report_corrections.png"
    fig.savefig(out / fn)
    plt.close(fig)
    return {"file": fn, "caption": "How far the registration moved each frame's tracker pose (top: position, "
                                   "bottom: rotation) over the recording; ticks on the axis mark the frames the "
                                   "tracker check flagged (by fault kind), crosses the frames it rejected."}
