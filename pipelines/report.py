"""report.json + report.html.

`build_report` makes the report dict (report.json) from the stages' outputs. The page (template,
pictures, 3D view) is built by pipelines.report_html from the result folder and that dict, so it can be
rebuilt later from the files alone (`report_html.write_html(out, report)`).
"""
from __future__ import annotations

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
        "drift_checks": reg.drift,
        "frames_detail": [_frame_detail(records[k], k, priors, reg) for k in range(len(records))],
        "status_counts": {s: reg.status.count(s) for s in sorted(set(reg.status))},
        "obstacles": obstacles.stats if obstacles is not None else None,
        "stitching": stitching,
        "frame_cache": _cache_stats(getattr(session, "frame_cache", None)),
        "files": files,
        "config": config_to_dict(cfg),
    }


def _cache_stats(cache) -> dict | None:
    """How often the passes found a frame decoded already (pipelines read each frame once)."""
    if cache is None:
        return None
    return {"hits": cache.hits, "misses": cache.misses, "mb": round(cache.bytes / 2 ** 20, 1)}


def _frame_detail(record, k: int, priors, reg) -> dict:
    return {"index": int(record.index), "t": float(priors.t[k]), "flags": priors.flag_names(k),
            "segment": int(priors.segment[k]), "status": reg.status[k], "used": bool(reg.used[k]),
            "correction_mm": float(1000 * reg.correction_m[k]), "correction_deg": float(reg.correction_deg[k]),
            "fitness": None if not np.isfinite(reg.fitness[k]) else float(reg.fitness[k])}


def write_report(out: Path, report: dict, fused, reg, priors, obstacles) -> None:
    """Write the pictures and report.html into `out` (report.json is written by the caller).

    The map, camera path and obstacles are read back from the files the earlier stages wrote there
    (map.ply, camera_poses.txt, obstacles.json); the in-memory arguments are kept for the callers."""
    import jinja2

    from scanmap.errors import ScanmapError, warn

    from .report_html import write_html

    try:
        report["pictures"] = write_html(out, report)
    except (ScanmapError, OSError, jinja2.TemplateError) as exc:
        # the map and the exports are written: a page that fails must not take report.json with it
        warn(f"{out}: report.html not written: {type(exc).__name__}: {exc}")
