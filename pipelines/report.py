"""report.json + report.html with PNG pictures (matplotlib, Agg backend).

Pictures: top and side views of the map with the boxes drawn, the camera trajectory coloured by the
size of the registration correction, and the flagged frames marked.
"""
from __future__ import annotations

import html
from pathlib import Path

import numpy as np

from scanmap.config import config_to_dict


def build_report(session, cfg, *, priors, clouds, reg, fusion, obstacles, stitching, files: dict,
                 timings: dict) -> dict:
    """The report dict (report.json) of one reconstruction: counts, timings, tracker faults, per-frame
    registration detail, obstacle and stitching summaries, the files written and the config used.

    ``session`` is the Session the stages saw (its frames are the frames used); the other arguments
    are the stages' outputs (pipelines.reconstruct). ``files`` and ``timings`` are kept by reference,
    so entries the caller adds later (the report's own) appear in the written JSON.
    """
    records = session.frames
    n_points = clouds.points_per_frame
    fused = fusion.fused
    return {
        "session": str(session.path), "kind": getattr(session, "kind", "scanmap"),
        "frames": len(records), "frames_used": int(reg.used.sum()),
        "points_per_frame_mean": float(n_points.mean()) if len(n_points) else 0.0,
        "map_points": len(fused), "voxel_size": fused.voxel, "free_space_removed": fusion.free_space_removed,
        "timings_s": timings,
        "faults": [e.to_dict() for e in priors.events],
        "segments": reg.segments,
        "icp_check": reg.checks,
        "frames_detail": [_frame_detail(records[k], k, priors, reg) for k in range(len(records))],
        "status_counts": {s: reg.status.count(s) for s in sorted(set(reg.status))},
        "obstacles": obstacles.stats if obstacles is not None else None,
        "stitching": stitching,
        "files": files,
        "config": config_to_dict(cfg),
    }


def _frame_detail(record, k: int, priors, reg) -> dict:
    return {"index": int(record.index), "t": float(priors.t[k]), "flags": priors.flag_names(k),
            "segment": int(priors.segment[k]), "status": reg.status[k], "used": bool(reg.used[k]),
            "correction_mm": float(1000 * reg.correction_m[k]), "correction_deg": float(reg.correction_deg[k]),
            "fitness": None if not np.isfinite(reg.fitness[k]) else float(reg.fitness[k])}


_EDGES = [(0, 1), (0, 2), (1, 3), (2, 3), (4, 5), (4, 6), (5, 7), (6, 7), (0, 4), (1, 5), (2, 6), (3, 7)]


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _views(out: Path, points_F, boxes_F, cams_F, corr_mm, flagged, max_points=60000):
    plt = _plt()
    rng = np.random.default_rng(0)
    sel = rng.choice(len(points_F), min(len(points_F), max_points), replace=False) if len(points_F) else []
    P = points_F[sel]
    files = []
    for name, (a, b), title in (("top", (0, 1), "top view (x, y)"), ("side_x", (0, 2), "side view (x, z)"),
                                ("side_y", (1, 2), "side view (y, z)")):
        fig, ax = plt.subplots(figsize=(7, 6), dpi=110)
        c = P[:, 2] if name == "top" else P[:, 3 - a - b] if False else P[:, 2]
        ax.scatter(P[:, a], P[:, b], s=0.3, c=c, cmap="viridis", linewidths=0, rasterized=True)
        for corners in boxes_F:
            for i, j in _EDGES:
                ax.plot([corners[i, a], corners[j, a]], [corners[i, b], corners[j, b]], color="tab:red", lw=0.8)
        if len(cams_F):
            sc = ax.scatter(cams_F[:, a], cams_F[:, b], c=corr_mm, cmap="plasma", s=12, zorder=3,
                            vmin=0, vmax=max(1.0, float(np.nanmax(corr_mm)) if len(corr_mm) else 1.0))
            if flagged.any():
                ax.scatter(cams_F[flagged, a], cams_F[flagged, b], s=60, facecolors="none",
                           edgecolors="black", lw=0.8, zorder=4, label="flagged frames")
                ax.legend(loc="upper right", fontsize=8)
            fig.colorbar(sc, ax=ax, label="pose correction [mm]", shrink=0.8)
        ax.set_aspect("equal")
        ax.set_title(f"{title}: map, boxes (red), cameras")
        ax.set_xlabel("xyz"[a] + " [m]")
        ax.set_ylabel("xyz"[b] + " [m]")
        fig.tight_layout()
        fn = f"report_{name}.png"
        fig.savefig(out / fn)
        plt.close(fig)
        files.append(fn)
    return files


def _trajectory_plot(out: Path, t, corr_mm, corr_deg, flags: dict, status):
    plt = _plt()
    fig, axes = plt.subplots(2, 1, figsize=(8, 5), dpi=110, sharex=True)
    axes[0].plot(t, corr_mm, ".-", lw=0.8)
    axes[0].set_ylabel("correction [mm]")
    axes[1].plot(t, corr_deg, ".-", lw=0.8, color="tab:orange")
    axes[1].set_ylabel("correction [deg]")
    axes[1].set_xlabel("t [s]")
    colours = {"invalid": "tab:red", "frozen": "tab:blue", "jump": "tab:green", "after_loss": "0.85"}
    for name, mask in flags.items():
        if name == "after_loss":
            continue
        for ax in axes:
            ax.scatter(t[mask], np.zeros(mask.sum()), marker="|", s=200, color=colours.get(name, "k"), label=name)
    rej = np.array([s == "rejected" for s in status])
    if rej.any():
        axes[0].scatter(t[rej], np.zeros(rej.sum()), marker="x", color="k", label="rejected")
    handles, labels = axes[0].get_legend_handles_labels()
    uniq = dict(zip(labels, handles))
    if uniq:
        axes[0].legend(uniq.values(), uniq.keys(), fontsize=8, loc="upper right")
    axes[0].set_title("registration correction per frame (flagged frames marked)")
    fig.tight_layout()
    fn = "report_corrections.png"
    fig.savefig(out / fn)
    plt.close(fig)
    return fn


def _stitching_section(out: Path, info: dict | None, table) -> str:
    """Contact sheet of the panoramas and the homography motions that disagree with the tracker."""
    if not info or "panoramas" not in info:
        status = (info or {}).get("status", "not run")
        return f"<p>{html.escape(str(status))}</p>"
    sheet = "".join(
        f'<figure><img src="{html.escape(str(Path(p).relative_to(out)))}" style="max-width:320px">'
        f"<figcaption>{html.escape(Path(p).name)}</figcaption></figure>" for p in info["panoramas"])
    summ = info.get("summary") or {}
    rows = [(k, f"{v:.3f}" if isinstance(v, float) else v) for k, v in summ.items() if not isinstance(v, (dict, list))]
    pairs = info.get("pairs", [])
    flagged = [p for p in pairs if p.get("flagged")]
    worst = sorted(pairs, key=lambda p: -(p.get("translation_mm") or 0))[:15]
    pair_rows = [(p["i"], p["j"], p["inliers"], f"{p['rotation_deg']:.2f}" if p.get("rotation_deg") is not None else "-",
                  f"{p['translation_mm']:.1f}" if p.get("translation_mm") is not None else "-",
                  "yes" if p.get("flagged") else "") for p in worst]
    return (f"<p>{len(info['panoramas'])} panoramas, {len(pairs)} stitched pairs, {len(flagged)} pairs disagree with "
            f"the tracker (see stitching.json).</p>{sheet}"
            + (table(rows, ("consistency", "")) if rows else "")
            + "<p>Pairs with the largest disagreement between homography motion and tracker motion:</p>"
            + table(pair_rows, ("frame i", "frame j", "inliers", "rotation [deg]", "translation [mm]", "flagged")))


def write_report(out: Path, report: dict, fused, reg, priors, obstacles) -> None:
    """Write the pictures and report.html into `out` (report.json is written by the caller)."""
    out = Path(out)
    T_wf = obstacles.T_world_floor if obstacles is not None else np.eye(4)
    R, o = T_wf[:3, :3], T_wf[:3, 3]
    pts_F = (fused.points - o) @ R
    boxes_F = [((b.corners() - o) @ R) for b in (obstacles.scene.boxes if obstacles is not None else [])]
    used = reg.used
    cams_F = (reg.T_world_camera[used, :3, 3] - o) @ R
    corr = 1000 * reg.correction_m[used]
    flagged = ~priors.healthy[used]
    pics = _views(out, pts_F, boxes_F, cams_F, corr, flagged)
    pics.append(_trajectory_plot(out, priors.t, 1000 * reg.correction_m, reg.correction_deg, priors.flags, reg.status))
    report["pictures"] = pics

    def table(rows, header):
        h = "".join(f"<th>{html.escape(str(x))}</th>" for x in header)
        body = "".join("<tr>" + "".join(f"<td>{html.escape(str(x))}</td>" for x in r) + "</tr>" for r in rows)
        return f"<table><tr>{h}</tr>{body}</table>"

    summary = [("session", report["session"]), ("frames / used", f"{report['frames']} / {report['frames_used']}"),
               ("map points", report["map_points"]), ("voxel", f"{report['voxel_size']} m"),
               ("frame status", ", ".join(f"{k}: {v}" for k, v in report["status_counts"].items()))]
    if report.get("obstacles"):
        ob = report["obstacles"]
        summary.append(("obstacles", f"{ob['boxes']} boxes ({ob['walls']} walls), {ob['box_volume_m3']:.3f} m3, "
                                     f"margin {1000 * ob['margin_m']:.1f} mm"))
    timing_rows = [(k, f"{v:.2f} s") for k, v in report["timings_s"].items()]
    fault_rows = [(e["kind"], f"{e['t_start']:.2f}", f"{e['t_end']:.2f}", f"{1000 * e['magnitude_m']:.1f}")
                  for e in report["faults"]]
    seg_rows = [(s["segment"], s.get("status"), s.get("healthy"), f"{s.get('correction_m', 0) * 1000:.1f}",
                 f"{s.get('correction_deg', 0):.3f}", f"{s.get('fitness', 0):.2f}") for s in report["segments"]]
    flagged_rows = [(f["index"], f"{f['t']:.2f}", " ".join(f["flags"]), f["status"], f"{f['correction_mm']:.1f}",
                     f"{f['correction_deg']:.3f}") for f in report["frames_detail"] if f["flags"] or f["status"] != "tracker"]
    check_rows = [(c["frame"], f"{c['icp_change_mm']:.2f}", f"{c['icp_change_deg']:.3f}", f"{c['fitness']:.2f}",
                   "yes" if c["plausible"] else "no") for c in report.get("icp_check", [])]
    stitch_html = _stitching_section(out, report.get("stitching"), table)
    imgs = "".join(f'<figure><img src="{p}" alt="{p}"><figcaption>{p}</figcaption></figure>' for p in pics)
    doc = f"""<!doctype html><html><head><meta charset="utf-8"><title>scanmap report</title>
<style>body{{font-family:sans-serif;margin:2em;max-width:1400px}} table{{border-collapse:collapse;margin:1em 0}}
td,th{{border:1px solid #ccc;padding:3px 8px;font-size:13px}} figure{{display:inline-block;margin:0.5em}}
img{{max-width:640px}}</style></head><body>
<h1>scanmap reconstruction</h1>
{table(summary, ("", ""))}
<h2>Pictures</h2>{imgs}
<h2>Tracker faults found</h2>{table(fault_rows, ("kind", "t start", "t end", "size [mm]")) if fault_rows else "<p>none</p>"}
<h2>Switching-bias segments</h2>{table(seg_rows, ("segment", "status", "healthy frames", "correction [mm]", "[deg]", "fitness")) if seg_rows else "<p>one segment</p>"}
<h2>Flagged or corrected frames</h2>{table(flagged_rows, ("frame", "t", "flags", "status", "corr [mm]", "[deg]")) if flagged_rows else "<p>none</p>"}
<h2>ICP check of healthy frames (leave-one-out)</h2>{table(check_rows, ("frame", "ICP change [mm]", "[deg]", "fitness", "plausible")) if check_rows else "<p>not run</p>"}
<h2>Panoramas and image-based motion check</h2>{stitch_html}
<h2>Timings</h2>{table(timing_rows, ("stage", "time"))}
<p>Machine-readable: <a href="report.json">report.json</a></p>
</body></html>
"""
    (out / "report.html").write_text(doc)
