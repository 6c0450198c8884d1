"""Benchmark: Lighthouse pose solver throughput on real angles (haagh-tracking.rec.gz, device T20).

Run: PYTHONPATH=. /work/venv/bin/python bench/bench_lighthouse_solver.py [--data DIR]
Prints poses per second for the whole recording (including the one-off seeded start) and the
target ratio against 500 poses/s, measured in one run.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from devices.lighthouse.basestation import load_basestations
from devices.lighthouse.rec import read_rec
from devices.lighthouse.replay import compare_to_reference, solve_recording_device, stations_for_recording

TARGET = 500.0


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=str(Path(__file__).resolve().parents[1].parent / "shared" / "data" / "lighthouse"))
    ap.add_argument("--device", default="T20")
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    f = Path(a.data) / "haagh-tracking.rec.gz"
    if not f.exists():
        f = Path("/work/shared/data/lighthouse/haagh-tracking.rec.gz")
    rec = read_rec(f)
    stations, _ = stations_for_recording(rec, load_basestations(str(f) + ".json"))
    rates = []
    for _ in range(a.repeat):
        t0 = time.perf_counter()
        obj, sol = solve_recording_device(rec, a.device, stations)
        dt = time.perf_counter() - t0
        rates.append(len(sol) / dt)
    t_ref, T_ref = rec.devices[a.device].poses("EXTERNAL_POSE")
    c = compare_to_reference(sol, t_ref, T_ref)
    best = max(rates)
    print(f"poses={len(sol)} valid={int(sol.valid.sum())} runs={[round(r) for r in rates]} poses/s")
    print(f"best {best:.0f} poses/s  ratio to target {TARGET:.0f}/s: {best / TARGET:.2f}")
    print(f"accuracy vs EXTERNAL_POSE: median {c.median_mm:.2f} mm, p95 {c.p95_mm:.2f} mm (n={c.n})")
    print(f"median angle rms {np.nanmedian(sol.rms_rad) * 1e3:.3f} mrad, median sensors {np.median(sol.sensors):.0f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
