"""report.json + report.html.

The page (template, pictures, 3D view) is built by pipelines.report_html from the result folder and the
report dict, so it can be rebuilt later from the files alone (`report_html.write_html(out, report)`).
"""
from __future__ import annotations

from pathlib import Path


def write_report(out: Path, report: dict, fused, reg, priors, obstacles) -> None:
    """Write the pictures and report.html into `out` (report.json is written by the caller).

    The map, camera path and obstacles are read back from the files the earlier stages wrote there
    (map.ply, camera_poses.txt, obstacles.json); the in-memory arguments are kept for the callers."""
    from .report_html import write_html

    report["pictures"] = write_html(out, report)
