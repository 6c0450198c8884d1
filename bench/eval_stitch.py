"""Stitching figures against simulator truth, per seed.

    PYTHONPATH=. python bench/eval_stitch.py WORKDIR --seeds 0 1 2 [--frames 80] [--faults all]
        [--close-passes N] [--exposure-change F] [--variant full|plane|raw] [--set KEY=VALUE ...] [--tag SUFFIX]
        [--session PATH ...]

Simulates each seed into WORKDIR/sim<seed> (reused if present), runs the stitching stage into
WORKDIR/stitch<seed>[-variant], prints one JSON line of figures per seed and a summary.
Variants: full (default config), plane (homography restricted to a depth plane, no PnP refinement),
raw (decomposition of the raw RANSAC homography, no depth plane, no refinement).
--session: recorded sessions too (e.g. the TUM slice), into WORKDIR/stitch-<name>, with the figures that
need no truth: a config trade's quality before and after (#14). Every run reads its frames through the
frame cache and with one BLAS thread, as ``scanmap reconstruct`` does, so cpu_s is the stage's CPU there.
Panorama figures (from stitching.json and the PNGs): frames in the merged panoramas, their area (nonzero
pixels, thousands), and the pairs' rotation disagreement with the tracker (median, p90) and flags.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("workdir")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--frames", type=int, default=80)
    ap.add_argument("--faults", default="all")
    ap.add_argument("--close-passes", type=int, default=0, help="simulator: close passes (issue 13)")
    ap.add_argument("--exposure-change", type=float, default=1.0, help="simulator: exposure factor range (1..4)")
    ap.add_argument("--variant", choices=["full", "plane", "raw"], default="full")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                    help="override [stitch] keys (values parsed as JSON, else strings)")
    ap.add_argument("--tag", default="", help="suffix of the output folders")
    ap.add_argument("--session", nargs="*", default=[], help="recorded sessions (no truth) stitched after the seeds")
    a = ap.parse_args()
    from scanmap.config import load_config
    from scanmap.session import open_session
    from devices.simulator.scan import simulate
    from pipelines.stitching.evaluate import evaluate
    from pipelines.stitching.run import run_stitching, write_outputs

    from scanmap.blas import one_blas_thread

    wd = Path(a.workdir)
    over = {"full": {}, "plane": {"refine_with_depth": False},
            "raw": {"refine_with_depth": False, "use_depth_plane": False}}[a.variant]
    for kv in a.set:
        k, v = kv.split("=", 1)
        try:
            over[k] = json.loads(v)
        except ValueError:
            over[k] = v
    cfg = load_config(None, {"stitch": over}).stitch
    runs = []
    for seed in a.seeds:
        sim = wd / f"sim{seed}"
        if not (sim / "truth" / "truth.json").exists():
            scfg = load_config(None, {"simulator": {"seed": seed, "frames": a.frames, "faults": a.faults,
                                                    "close_passes": a.close_passes,
                                                    "exposure_change": a.exposure_change}}).simulator
            simulate(sim, scfg)
        runs.append((seed, sim / "session", sim / "truth", f"stitch{seed}"))
    runs += [(Path(p).name, Path(p), None, f"stitch-{Path(p).name}") for p in a.session]
    for name, path, truth, folder in runs:
        # the frame cache as in reconstruct, so that cpu_s is the stage's own work, not the PNG decoding
        session = open_session(path).cache_frames(2 ** 30)
        with one_blas_thread():
            t0, c0 = time.perf_counter(), time.process_time()
            res = run_stitching(session, cfg)
            dt, cpu = time.perf_counter() - t0, time.process_time() - c0
        out = wd / (folder + ("" if a.variant == "full" else f"-{a.variant}") + a.tag)
        js = write_outputs(res, out)
        st = json.loads(js.read_text())
        fig = {"seed": name, "variant": a.variant, "set": over, "seconds": round(dt, 2), "cpu_s": round(cpu, 2),
               **panorama_figures(st, out)}
        if truth is not None:
            fig.update(evaluate(session, st, truth))
            fig.pop("missed_pairs")
        print(json.dumps({k: (round(v, 3) if isinstance(v, float) else v) for k, v in fig.items()}), flush=True)
    return 0


def panorama_figures(st: dict, out: Path) -> dict:
    """What a stitching trade may cost without truth to tell: frames stitched, paired and merged, the merged
    panoramas' area (nonzero pixels / 1000), the pairs' disagreement with the tracker and its flags."""
    import cv2

    area = 0
    for m in st["merged"]:
        if m["path"]:
            area += int(cv2.countNonZero(cv2.imread(str(out / m["path"]), cv2.IMREAD_GRAYSCALE)))
    rot = st["consistency"]["rotation_deg"]
    return {"frames_used": len(st["frames_used"]), "pairs": len(st["pairs"]),
            "merged_panoramas": len(st["merged"]), "merged_frames": sum(len(m["frames"]) for m in st["merged"]),
            "merged_area_kpx": area / 1000, "tracker_rotation_median_deg": rot["median"],
            "tracker_rotation_p90_deg": rot["p90"], "flagged_pairs": st["consistency"]["flagged"]}


if __name__ == "__main__":
    raise SystemExit(main())
