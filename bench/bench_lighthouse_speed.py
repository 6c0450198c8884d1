"""Benchmark: every shared Lighthouse recording solved end to end, speed against real time and agreement.

Run: PYTHONPATH=. /work/main/.venv/bin/python bench/bench_lighthouse_speed.py [--data DIR] [--only NAME] [--imu] [--bad]
     [--repeat N]
Per recording (the same path as `scanmap lighthouse solve`: read, stations, every device solved):
duration of the data, wall-clock and CPU seconds of read + solve, their ratio to real time
(duration / time: 10 = ten times faster than real time), and per device the share of its time with a
valid pose, the verdict, and the agreement with the reference the file carries (libsurvive's
EXTERNAL_POSE where present, else its own POSE output, on the device's clock as in
bench_lighthouse_accuracy): median and p95 position error in mm after a 1 s settle, and the share of the reference's time span covered by valid poses. `--imu` also
compares the IMU-rate poses. Targets (issue #15): ratio >= 10 on every recording, never below 0.5;
median <= 2 mm, p95 <= 10 mm, coverage >= 90 % where there is a reference.
`--bad` also solves damaged copies of the recordings (truncated, corrupted gzip, garbled lines, station
poses that are wrong, another setup's calibration): the same ratios, which must stay >= 0.5 (no input
takes longer than twice its duration), with the share solved and the number of warnings.
"""
from __future__ import annotations

import argparse
import gzip
import random
import re
import shutil
import tempfile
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
        t, T, ok = d.imu_poses()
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


def _wrong_poses(text: str) -> str:
    """A libsurvive calibration whose station poses are off by 0.8 m and 70 degrees (a moved setup)."""
    from scipy.spatial.transform import Rotation

    def move(m):
        v = [float(x) for x in re.findall(r'"([-0-9.e]+)"', m.group(1))]
        q = Rotation.from_euler("z", 70, degrees=True) * Rotation.from_quat([v[4], v[5], v[6], v[3]])
        x, y, z, w = q.as_quat()
        p = [v[0] + 0.8, v[1] - 0.5, v[2] + 0.3, w, x, y, z]
        return '"pose":[' + ",".join(f'"{a:.6f}"' for a in p) + "]"
    return re.sub(r'"pose":\[([^\]]*)\]', move, text)


def damaged_inputs(data: Path, tmp: Path) -> list[tuple[str, str, str | None]]:
    """(label, source, calibration or None) of damaged copies of the shared files, written to `tmp`."""
    rng = random.Random(7)
    out = []
    for name in ("haagh-tracking.rec.gz", "tracker-lh-move.pcap.gz"):
        src = data / name
        raw = src.read_bytes()
        for label, blob in (("cut at 40 %", raw[: int(len(raw) * 0.4)]),
                            ("40 bytes flipped", bytes(b ^ 0xFF if rng.random() < 40 / len(raw) else b for b in raw))):
            dst = tmp / f"{label.replace(' ', '_').replace('%', '')}-{name}"
            dst.write_bytes(blob)
            for side in (".json", ".usbdevs"):
                if Path(str(src) + side).exists():
                    shutil.copy(str(src) + side, str(dst) + side)
            out.append((f"{name} ({label})", f"pcap://{dst}" if ".pcap" in name else str(dst), None))
    lines = _prefix_lines(data / "lh2_test_cal.rec.gz")
    garbled = []
    for line in lines:
        p = line.split(" ")
        if len(p) > 4 and rng.random() < 0.2:
            rng.shuffle(p)
        garbled.append(" ".join(p))
    g = tmp / "garbled-lh2_test_cal.rec.gz"
    g.write_bytes(gzip.compress("".join(garbled).encode()))
    shutil.copy(data / "lh2_test_cal.rec.gz.json", str(g) + ".json")
    out.append(("lh2_test_cal.rec.gz (20 % of lines shuffled)", str(g), None))
    wrong = tmp / "wrong-poses.json"
    wrong.write_text(_wrong_poses((data / "lh2_test_cal.pcap.gz.json").read_text()))
    out.append(("lh2_test_cal.pcap.gz (station poses 0.8 m, 70 deg off)", f"pcap://{data / 'lh2_test_cal.pcap.gz'}", str(wrong)))
    out.append(("haagh-tracking.rec.gz (another setup's calibration)", str(data / "haagh-tracking.rec.gz"),
                str(data / "lh2_test_cal.rec.gz.json")))
    return out


def _prefix_lines(path: Path) -> list[str]:
    from devices.lighthouse.gzio import iter_gzip_lines
    return [line + "\n" for line in iter_gzip_lines(path, [])]


def bench_damaged(data: Path) -> None:
    print("\ndamaged inputs (target: x_rt_cpu >= 0.5, never longer than twice the data's duration)")
    with tempfile.TemporaryDirectory() as d:
        for label, src, cal in damaged_inputs(data, Path(d)):
            w0, c0 = time.perf_counter(), time.process_time()
            try:
                res = solve_file(src, calibration=cal)
            except ScanmapError as e:
                print(f"{label:58s} error (one line): {e}")
                continue
            wall, cpu = time.perf_counter() - w0, time.process_time() - c0
            dur = res.duration_s
            solved = ", ".join(f"{x.name} {np.mean(x.sol.valid) if len(x.sol) else 0:.0%}" for x in res.devices) or "none"
            print(f"{label:58s} {dur:6.1f} {wall:6.2f} {cpu:6.2f} {dur / wall:6.1f} {dur / cpu:8.1f}  valid: {solved}; "
                  f"{len(res.warnings)} warning(s)", flush=True)


def _warm_up() -> None:
    """Import what `solve_file` imports lazily, so the first recording's time is not the imports'."""
    import devices.lighthouse.imu  # noqa: F401
    import devices.lighthouse.pcap  # noqa: F401
    import devices.lighthouse.rec  # noqa: F401
    import devices.lighthouse.replay  # noqa: F401
    import devices.lighthouse.unsynced  # noqa: F401
    import scanmap.geometry  # noqa: F401


def _timed(src: str, repeat: int):
    """(result, wall s, CPU s) of `solve_file(src)`, the run of least CPU time of `repeat`."""
    best = None
    for _ in range(max(repeat, 1)):
        w0, c0 = time.perf_counter(), time.process_time()
        res = solve_file(src)
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
        if best is None or cpu < best[2]:
            best = (res, wall, cpu)
    return best


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=str(Path(__file__).resolve().parents[1].parent / "shared" / "data" / "lighthouse"))
    ap.add_argument("--only", action="append", help="only this file (repeatable)")
    ap.add_argument("--imu", action="store_true", help="also compare the IMU-rate poses with the reference")
    ap.add_argument("--bad", action="store_true", help="also time damaged copies of the recordings")
    ap.add_argument("--repeat", type=int, default=1,
                    help="solve each recording this many times and keep the least CPU time (a shared machine)")
    a = ap.parse_args()
    data = Path(a.data)
    if not data.exists():
        data = Path("/work/shared/data/lighthouse")
    print(f"machine: {machine_speed():.0f} ns per reference loop iteration (free modern core: ~30-60)")
    print(f"{'recording':36s} {'dur_s':>6s} {'wall_s':>6s} {'cpu_s':>6s} {'x_rt':>6s} {'x_rt_cpu':>8s}  device "
          f"{'valid':>6s} {'verdict':17s} {'ref':13s} {'med_mm':>7s} {'p95_mm':>7s} {'cover':>6s}"
          + ("  imu_hz imu_med imu_p95" if a.imu else ""))
    _warm_up()
    for name in a.only or FILES:
        f = data / name
        src = f"pcap://{f}" if ".pcap" in name else str(f)
        try:
            res, wall, cpu = _timed(src, a.repeat)
        except ScanmapError as e:
            print(f"{name:36s} not solved: {e}")
            continue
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
    if a.bad:
        bench_damaged(data)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
