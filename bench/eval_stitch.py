"""Stitching figures against simulator truth, per seed.

    PYTHONPATH=. python bench/eval_stitch.py WORKDIR --seeds 0 1 2 [--frames 80] [--faults all]
        [--close-passes N] [--exposure-change F] [--variant full|plane|raw] [--set KEY=VALUE ...] [--tag SUFFIX]

Simulates each seed into WORKDIR/sim<seed> (reused if present), runs the stitching stage into
WORKDIR/stitch<seed>[-variant], prints one JSON line of figures per seed and a summary.
Variants: full (default config), plane (homography restricted to a depth plane, no PnP refinement),
raw (decomposition of the raw RANSAC homography, no depth plane, no refinement).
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
    a = ap.parse_args()
    from scanmap.config import load_config
    from scanmap.session import open_session
    from devices.simulator.scan import simulate
    from pipelines.stitching.evaluate import evaluate
    from pipelines.stitching.run import run_stitching, write_outputs

    wd = Path(a.workdir)
    rows = []
    for seed in a.seeds:
        sim = wd / f"sim{seed}"
        if not (sim / "truth" / "truth.json").exists():
            scfg = load_config(None, {"simulator": {"seed": seed, "frames": a.frames, "faults": a.faults,
                                                    "close_passes": a.close_passes,
                                                    "exposure_change": a.exposure_change}}).simulator
            simulate(sim, scfg)
        over = {"full": {}, "plane": {"refine_with_depth": False},
                "raw": {"refine_with_depth": False, "use_depth_plane": False}}[a.variant]
        for kv in a.set:
            k, v = kv.split("=", 1)
            try:
                over[k] = json.loads(v)
            except ValueError:
                over[k] = v
        cfg = load_config(None, {"stitch": over}).stitch
        session = open_session(sim / "session")
        t0, c0 = time.perf_counter(), time.process_time()
        res = run_stitching(session, cfg)
        dt, cpu = time.perf_counter() - t0, time.process_time() - c0
        out = wd / (f"stitch{seed}" + ("" if a.variant == "full" else f"-{a.variant}") + a.tag)
        js = write_outputs(res, out)
        fig = evaluate(session, json.loads(js.read_text()), sim / "truth")
        fig.pop("missed_pairs")
        fig = {"seed": seed, "variant": a.variant, "seconds": round(dt, 2), "cpu_s": round(cpu, 2), **fig}
        rows.append(fig)
        print(json.dumps({k: (round(v, 3) if isinstance(v, float) else v) for k, v in fig.items()}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
