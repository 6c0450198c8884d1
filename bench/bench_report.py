"""Report stage cost and page weight: report.html for a result folder (one run).

Prints the CPU seconds of write_html (pictures + 3D view + template, imports excluded), the page size,
and, when a headless Chromium is installed, the browser's CPU seconds for the page against a blank page
and against a page of the 3D view alone with 2 points and a box (the same machine, the same run: the
ratios are the figures that carry to other machines), and the page's own time to its drawn 3D view
(data-render-ms). Targets (#16): report stage <= 3 s, page < 10 MB for a 500,000-point map, 3D view
drawn in < 3 s.

    PYTHONPATH=. python bench/bench_report.py [RESULT_FOLDER]   # default: a synthetic 500,000-point map
"""
from __future__ import annotations

import argparse
import json
import re
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def synthetic_result(out: Path, n: int = 500_000) -> dict:
    """A result folder: a floor and a table of n map points, the table scene's boxes, a camera arc."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from export_scenes import table_scene

    from pipelines.export import write_exports
    from pipelines.export.ply import write_map_ply
    from pipelines.fusion import FusedMap
    from pipelines.reconstruct import write_tum

    rng = np.random.default_rng(0)
    p = np.c_[rng.uniform(-2, 4, n), rng.uniform(-2, 3, n), np.zeros(n)]
    p[: n // 5, 2] = 0.76
    fused = FusedMap(p, np.tile([0.0, 0.0, 1.0], (n, 1)), np.ones(n), np.ones(n, int), np.ones(n, int), 0.01)
    write_map_ply(out / "map.ply", fused)
    write_exports(table_scene(), out)
    k = 100
    T = np.tile(np.eye(4), (k, 1, 1))
    T[:, :3, 3] = np.c_[np.cos(np.linspace(0, 3, k)) * 3, np.sin(np.linspace(0, 3, k)) * 3, np.full(k, 1.5)]
    write_tum(out / "camera_poses.txt", np.arange(k) * 0.2, T)
    frames = [{"index": i, "t": 0.2 * i, "flags": [], "status": "tracker", "used": True, "correction_mm": 0.0,
               "correction_deg": 0.0} for i in range(k)]
    return {"session": "synthetic", "frames": k, "frames_used": k, "map_points": n, "voxel_size": 0.01,
            "frames_detail": frames, "obstacles": {"boxes": 3, "margin_m": 0.01}, "files": {"map": "map.ply"}}


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def browser(page: Path) -> tuple[float, str]:
    """(CPU seconds of all chromium processes, the DOM) for one headless load of `page`."""
    exe = next(p for p in (shutil.which(n) for n in ("chromium", "chromium-browser", "google-chrome")) if p)
    c0 = _children_cpu()
    r = subprocess.run([exe, "--headless", "--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader",
                        "--window-size=1300,2400", "--dump-dom", page.as_uri()], capture_output=True, text=True,
                       timeout=900)
    return _children_cpu() - c0, r.stdout


def _view_only(path: Path) -> Path:
    """A page with only the 3D view of two points and one box: what any page with this WebGL view costs
    (three.js parsed, a context, a first frame), so the report's own share is page minus this."""
    from types import SimpleNamespace

    from pipelines.report_view3d import view3d_div
    from scanmap.obstacles import Box

    box = Box("b", np.eye(4), np.ones(3))
    view = SimpleNamespace(points_F=np.array([[0.0, 0, 0], [1, 1, 1]]), boxes=[box], boxes_F=[box.corners()],
                           cams_F=np.zeros((1, 3)), cam_t=np.zeros(1), corr_mm=np.zeros(1))
    path.write_text("<html><body>" + view3d_div(view) + "</body></html>")
    return path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", nargs="?", help="a reconstruct result folder (default: synthetic 500k points)")
    args = ap.parse_args()
    from pipelines.report_html import write_html

    tmp = Path(tempfile.mkdtemp(prefix="bench_report_"))
    if args.folder:
        out = Path(args.folder)
        report = json.loads((out / "report.json").read_text())
    else:
        out = tmp
        report = synthetic_result(out)
    import matplotlib  # noqa: F401  (imports are not the stage's cost)

    c0 = time.process_time()
    write_html(out, report)
    figures = {"report_cpu_s": round(time.process_time() - c0, 2),
               "page_mb": round((out / "report.html").stat().st_size / 1e6, 2), "map_points": report.get("map_points")}
    if any(shutil.which(n) for n in ("chromium", "chromium-browser", "google-chrome")):
        (tmp / "blank.html").write_text("<html><body>blank</body></html>")
        blank_cpu, _ = browser(tmp / "blank.html")
        view_cpu, _ = browser(_view_only(tmp / "view_only.html"))
        page_cpu, dom = browser(out / "report.html")
        m = re.search(r'data-render-ms="(\d+)"', dom)
        figures.update(browser_cpu_blank_s=round(blank_cpu, 2), browser_cpu_view_only_s=round(view_cpu, 2),
                       browser_cpu_page_s=round(page_cpu, 2),
                       browser_cpu_ratio=round(page_cpu / max(blank_cpu, 1e-3), 2),
                       render_ms=int(m.group(1)) if m else None,
                       drawn="webgl" if 'data-rendered="webgl"' in dom else "no")
    print(json.dumps(figures, indent=1))


if __name__ == "__main__":
    main()
