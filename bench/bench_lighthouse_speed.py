"""Benchmark: every shared Lighthouse recording solved end to end, speed against real time and agreement.

Run: PYTHONPATH=. /work/main/.venv/bin/python bench/bench_lighthouse_speed.py [--data DIR] [--only NAME] [--imu]
Per recording (the same path as `scanmap lighthouse solve`: read, stations, every device solved):
duration of the data, wall-clock and CPU seconds of read + solve, their ratio to real time
(duration / time: 10 = ten times faster than real time), and per device the share of its time with a
valid pose, the verdict, and the agreement with the reference the file carries (libsurvive's
EXTERNAL_POSE where present, else its own POSE output): median and p95 position error in mm after
a 1 s settle, and the share of the reference's time span covered by valid poses. `--imu` also
compares the IMU-rate poses. Targets (issue #15): ratio >= 10 on every recording, never below 0.5;
median <= 2 mm, p95 <= 10 mm, coverage >= 90 % where there is a reference.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from devices.lighthouse.merit import covered_share, figure_of_merit
from devices.lighthouse.offline import solve_file
from devices.lighthouse.replay import compare_to_reference
from devices.lighthouse.solver import PoseSolution
from scanmap.errors import ScanmapError

FILES = ["haagh-tracking.rec.gz", "index-yank-up-down.rec.gz", "lh1_test_cal.rec.gz", "lh2_test_cal.rec.gz",
         "lh2_test_cal.pcap.gz", "tracker-lh-move.pcap.gz", "tracker-gen2-buttons.pcap.gz",
         "tracker-gen2-wired-buttons.pcap.gz", "tracker-gen1-wired-buttons.pcap.gz"]


def agreement(d, settle_s: float = 1.0, imu: bool = False) -> tuple[str, float, float, float, int]:
    """(reference kind, median mm, p95 mm, coverage of the reference span, n compared) of one device."""
    if d.reference is None:
        return "-", np.nan, np.nan, np.nan, 0
    kind, t_ref, T_ref = d.reference
    sol = d.sol
    if imu and d.imu is not None:
        from devices.lighthouse.imu import imu_rate_poses
        t, T, ok = imu_rate_poses(sol, *d.imu)
        z = np.zeros(len(t))
        sol = PoseSolution(t, T, ok, z, z, z, z, z)
    # libsurvive's own start-up: compare from its first reference sample on
    keep = sol.t >= t_ref[0]
    sub = PoseSolution(*(getattr(sol, k)[keep] for k in ("t", "T_world_obj", "valid", "rms_rad", "sensors",
                                                          "measurements", "stations", "rejected")))
    c = compare_to_reference(sub, t_ref, T_ref, settle_s=settle_s)
    cover = covered_share(d.sol.t[d.sol.valid], (float(t_ref[0]), float(t_ref[-1])), 0.05)
    return kind, c.median_mm, c.p95_mm, cover, c.n


def machine_speed() -> float:
    """ns per iteration of a fixed pure-Python loop (a free modern core: about 30-60 ns): how loaded this
    machine is while the figures are taken (the solver's per-cycle work is mostly Python-level numpy calls)."""
    c0 = time.process_time()
    x = 0
    for i in range(1_000_000):
        x += i
    return (time.process_time() - c0) * 1e3


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=str(Path(__file__).resolve().parents[1].parent / "shared" / "data" / "lighthouse"))
    ap.add_argument("--only", action="append", help="only this file (repeatable)")
    ap.add_argument("--imu", action="store_true", help="also compare the IMU-rate poses with the reference")
    a = ap.parse_args()
    data = Path(a.data)
    if not data.exists():
        data = Path("/work/shared/data/lighthouse")
    print(f"machine: {machine_speed():.0f} ns per reference loop iteration (free modern core: ~30-60)")
    print(f"{'recording':36s} {'dur_s':>6s} {'wall_s':>6s} {'cpu_s':>6s} {'x_rt':>6s} {'x_rt_cpu':>8s}  device "
          f"{'valid':>6s} {'verdict':17s} {'ref':13s} {'med_mm':>7s} {'p95_mm':>7s} {'cover':>6s}"
          + ("  imu_hz imu_med imu_p95" if a.imu else ""))
    for name in a.only or FILES:
        f = data / name
        src = f"pcap://{f}" if ".pcap" in name else str(f)
        w0, c0 = time.perf_counter(), time.process_time()
        try:
            res = solve_file(src)
        except ScanmapError as e:
            print(f"{name:36s} not solved: {e}")
            continue
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
        dur = res.duration_s
        head = f"{name:36s} {dur:6.1f} {wall:6.2f} {cpu:6.2f} {dur / wall:6.1f} {dur / cpu:8.1f}"
        if not res.devices:
            print(head + "  (no device solved: " + "; ".join(res.warnings[-1:]) + ")")
        for i, d in enumerate(res.devices):
            fm = figure_of_merit(d.name, d.sol, res.stations, d.t_span, d.stations_seen)
            kind, med, p95, cover, n = agreement(d)
            row = (head if i == 0 else " " * len(head)) + f"  {d.name:6s} {fm.valid_share:6.1%} {fm.verdict:17s} " \
                f"{kind:13s} {med:7.2f} {p95:7.2f} {cover:6.1%}"
            if a.imu and d.imu is not None:
                _, imed, ip95, _, ni = agreement(d, imu=True)
                row += f"  {len(d.imu[0]) / max(d.duration_s, 1e-9):6.0f} {imed:7.2f} {ip95:7.2f}"
            print(row, flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
