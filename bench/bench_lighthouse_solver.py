"""Benchmark: Lighthouse pose solver throughput on real angles (haagh-tracking.rec.gz, device T20).

Run: PYTHONPATH=. /work/venv/bin/python bench/bench_lighthouse_solver.py [--data DIR]
Prints poses per second for the whole recording (including the one-off seeded start) and the
target ratio against 500 poses/s, measured in one run, both per wall-clock second and per CPU
second of this process (the machine is shared: the CPU figure is what one free core would give).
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
    rates, cpu_rates = [], []
    for _ in range(a.repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        obj, sol = solve_recording_device(rec, a.device, stations)
        dt, dc = time.perf_counter() - t0, time.process_time() - c0
        rates.append(len(sol) / dt)
        cpu_rates.append(len(sol) / dc)
    t_ref, T_ref = rec.devices[a.device].poses("EXTERNAL_POSE")
    c = compare_to_reference(sol, t_ref, T_ref)
    best = max(rates)
    best_cpu = max(cpu_rates)
    print(f"poses={len(sol)} valid={int(sol.valid.sum())} wall runs={[round(r) for r in rates]} poses/s, "
          f"cpu runs={[round(r) for r in cpu_rates]} poses/cpu-s")
    print(f"best wall {best:.0f} poses/s (ratio to {TARGET:.0f}/s: {best / TARGET:.2f}); "
          f"best cpu {best_cpu:.0f} poses/cpu-s (ratio {best_cpu / TARGET:.2f})")
    print(f"accuracy vs EXTERNAL_POSE: median {c.median_mm:.2f} mm, p95 {c.p95_mm:.2f} mm (n={c.n})")
    print(f"median angle rms {np.nanmedian(sol.rms_rad) * 1e3:.3f} mrad, median sensors {np.median(sol.sensors):.0f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
