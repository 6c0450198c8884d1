"""Benchmark: `scanmap simulate` of 80 frames and the tracker-only baseline evaluation, in one run.

Run: PYTHONPATH=. /work/venv/bin/python bench/bench_simulate.py [--frames 80] [--seed 1] [--keep DIR]
Prints wall and CPU seconds of each stage and the ratio against the 60 s budget for 80 frames
(a ratio below 1 meets it). The machine is shared: CPU seconds are the steadier figure.
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

BUDGET_S = 60.0


def _timed(fn):
    w, c = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - w, time.process_time() - c


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=80)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--keep", help="simulate into this folder (kept) instead of a temporary one")
    a = ap.parse_args()
    from devices.simulator.scan import simulate
    from devices.simulator.truth import load_truth
    from pipelines.evaluate import evaluate_baseline
    from scanmap.config import SimulatorConfig

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(a.keep) if a.keep else Path(tmp) / "sim"
        res, w1, c1 = _timed(lambda: simulate(out, SimulatorConfig(seed=a.seed, frames=a.frames, faults="all")))
        truth = load_truth(out / "truth")
        _, w2, c2 = _timed(lambda: evaluate_baseline(truth))
    print(f"simulate {a.frames} frames: wall {w1:.1f} s, cpu {c1:.1f} s, "
          f"ratio to {BUDGET_S:.0f} s budget (scaled to 80 frames) {w1 * 80 / a.frames / BUDGET_S:.2f}")
    print(f"evaluate baseline: wall {w2:.1f} s, cpu {c2:.1f} s; {res.surface_samples} surface samples")


if __name__ == "__main__":
    main()
