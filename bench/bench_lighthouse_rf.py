"""Benchmark: a moving device of a wired recording re-encoded as a Watchman RF capture (raw mode 1) and solved.

Run: PYTHONPATH=. /work/main/.venv/bin/python bench/bench_lighthouse_rf.py [--device KN1] [--seeds N | --seed S ...]
     [--light-only] [--outages R]
haagh-tracking.rec.gz's device (KN1: an Index controller swung at up to 2.8 m/s; T20 nearly still) is
re-encoded with `tests/watchman_lh2_synth.py` (what the radio loses, as the shared RF captures show it, drawn
with each seed; seeds drawn fresh unless given, and printed) and solved through the `pcap://` path like any
capture, with the station poses of the recording's frame. Per seed: the share of the device's time with a valid
pose (the figure of merit's), the agreement with the recording's EXTERNAL_POSE reference (median / p95 mm, 1 s
settle), and with the wired solve of the same device (median / p95 mm, median deg); the wired solve's own
figures first, then the capture with no packet lost on the air (the radio's queue and
packet sizes only), and each seed against it too. --outages R: R outages a second (0.2-1.0 s, every packet lost;
`watchman_lh2_synth.loss_runs`) on top of the short loss runs. Target (issue #15): the RF capture of a moving tracker solved over >= 80 % of its duration.
"""
from __future__ import annotations

import argparse
import random
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from devices.lighthouse.basestation import load_basestations      # noqa: E402
from devices.lighthouse.merit import figure_of_merit               # noqa: E402
from devices.lighthouse.offline import solve_file                  # noqa: E402
from devices.lighthouse.rec import read_rec                        # noqa: E402
from devices.lighthouse.replay import compare_to_reference, stations_for_recording   # noqa: E402
from watchman_lh2_synth import agreement, calibration_with_poses, rf_capture_of     # noqa: E402

HOST_OFFSET = 100.0
REC = "haagh-tracking.rec.gz"


def _row(label: str, share: float, ref, d_pos=None, d_rot=None, extra: str = "") -> str:
    s = f"{label:>10} | {share:6.1%} | {ref.median_mm:6.2f} / {ref.p95_mm:6.2f}"
    if d_pos is not None and len(d_pos):
        s += f" | {np.median(d_pos) * 1e3:5.2f} / {np.percentile(d_pos, 95) * 1e3:5.2f} mm, {np.degrees(np.median(d_rot)):.3f} deg"
    return s + extra


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=str(Path(__file__).resolve().parents[2] / "shared" / "data" / "lighthouse"))
    ap.add_argument("--device", default="KN1")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--seed", type=int, action="append")
    ap.add_argument("--light-only", action="store_true", help="no IMU fusion (light poses only)")
    ap.add_argument("--outages", type=float, default=0.0, help="outages a second (0.2-1.0 s long)")
    a = ap.parse_args()
    data = Path(a.data)
    if not (data / REC).exists() and (Path("/work/shared/data/lighthouse") / REC).exists():
        data = Path("/work/shared/data/lighthouse")
    seeds = a.seed or [random.SystemRandom().randrange(1 << 31) for _ in range(a.seeds)]
    print("seeds:", " ".join(map(str, seeds)))
    smooth = not a.light_only
    rec = read_rec(data / REC)
    stations, _ = stations_for_recording(rec, load_basestations(data / (REC + ".json")))
    wired = next(x for x in solve_file(data / REC, devices=[a.device], smooth=smooth).devices if x.name == a.device)
    kind, t_ref, T_ref = wired.reference
    fw = figure_of_merit(a.device, wired.sol, stations, wired.t_span, wired.stations_seen)
    print(f"{a.device}: {kind} reference; share | reference median / p95 mm | against the wired solve")
    print(_row("wired", fw.valid_share, compare_to_reference(wired.sol, t_ref, T_ref)))
    shares, meds, p95s = [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        calib = Path(tmp) / "stations.json"
        calib.write_text(calibration_with_poses((data / (REC + ".json")).read_text(),
                                                {b.channel: b.T_world_lh for b in stations}))
        for seed in [None] + seeds:            # first the capture with no packet lost on the air
            path = Path(tmp) / f"rf-{seed}.pcap.gz"
            info = rf_capture_of(rec.devices[a.device], path, seed or 0, HOST_OFFSET, lose=seed is not None,
                                 outages_per_s=a.outages)
            c0 = time.process_time()
            res = solve_file(f"pcap://{path}", calibration=calib, smooth=smooth)
            cpu = time.process_time() - c0
            rf, = res.devices
            rf.sol.t = rf.sol.t - HOST_OFFSET
            span = (info["t_first"], info["t_last"])
            fm = figure_of_merit(a.device, rf.sol, res.stations, span, rf.stations_seen)
            dp, da = agreement(rf.sol, wired.sol)
            extra = f" | {info['packets']} packets, CPU {cpu:.2f} s"
            if seed is None:
                lossless = rf.sol
                print(_row("no loss", fm.valid_share, compare_to_reference(rf.sol, t_ref, T_ref), dp, da, extra))
                continue
            shares.append(fm.valid_share), meds.append(np.median(dp)), p95s.append(np.percentile(dp, 95))
            lp, la = agreement(rf.sol, lossless)
            extra += f" | vs no loss {np.median(lp) * 1e3:.2f} / {np.percentile(lp, 95) * 1e3:.2f} mm, {np.degrees(np.median(la)):.3f} deg"
            print(_row(str(seed), fm.valid_share, compare_to_reference(rf.sol, t_ref, T_ref), dp, da, extra))
    print(f"RF over {len(seeds)} seeds: share min {min(shares):.1%}; against wired: median max {max(meds) * 1e3:.2f} mm, "
          f"p95 max {max(p95s) * 1e3:.2f} mm")


if __name__ == "__main__":
    main()
