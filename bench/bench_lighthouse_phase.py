"""Benchmark: how much a device's light poses depend on where the solver's cycle windows fall (issue #15).

Run: PYTHONPATH=. /work/main/.venv/bin/python bench/bench_lighthouse_phase.py [--devices KN1 KN0 T20] [--shifts-ms 0 4 8 12 16]
haagh-tracking.rec.gz's devices (KN1 an Index controller swung at up to 2.8 m/s, KN0 15 cm of motion, T20 10 cm)
solved from their light only (`solver.solve_devices`), once per phase of the 20 ms windows (the origin of the cycles
moved by each shift). Per phase: the share of cycles with a valid pose, the agreement with the recording's
EXTERNAL_POSE reference (median / p95 mm, median deg, 1 s settle) and with the first phase's poses interpolated at
its times (median / p95 mm, median deg): the scatter the windows' phase puts into the poses. Last, each device's
per-cycle 1-sigma from its own fit (the Gauss-Newton covariance, jtj scaled by the cycle's rms, so the model's
misfit counts as noise: an upper figure): a phase scatter below it is the cycles' own noise drawn on other data,
which no placing of the windows takes out. CPU seconds of the solves printed.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from devices.lighthouse.basestation import load_basestations      # noqa: E402
from devices.lighthouse.model import object_from_config            # noqa: E402
from devices.lighthouse.offline import solve_file                  # noqa: E402
from devices.lighthouse.rec import read_rec                        # noqa: E402
from devices.lighthouse.replay import compare_to_reference, measurements_from_recording, stations_for_recording  # noqa: E402
from devices.lighthouse.solver import CycleSolver, SolverConfig, short_recording_cfg, solve_devices  # noqa: E402
from watchman_lh2_synth import agreement                           # noqa: E402

REC = "haagh-tracking.rec.gz"
CYCLE_S = 0.02


def fit_sigma(sol) -> tuple[float, float]:
    """Median per-cycle 1-sigma (rad, m; 3-D) of the valid cycles from their fit's jtj (6,6) and rms."""
    rot, pos = [], []
    for i in np.flatnonzero(sol.valid):
        J = sol.jtj[i]
        if not np.all(np.isfinite(J)) or np.linalg.cond(J) > 1e12:
            continue
        C = np.linalg.inv(J) * sol.rms_rad[i] ** 2
        rot.append(np.sqrt(np.trace(C[:3, :3])))
        pos.append(np.sqrt(np.trace(C[3:, 3:])))
    return float(np.median(rot)), float(np.median(pos))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=str(Path(__file__).resolve().parents[2] / "shared" / "data" / "lighthouse"))
    ap.add_argument("--devices", nargs="+", default=["KN1", "KN0", "T20"])
    ap.add_argument("--shifts-ms", nargs="+", type=float, default=[0, 4, 8, 12, 16])
    a = ap.parse_args()
    data = Path(a.data)
    if not (data / REC).exists():
        data = Path("/work/shared/data/lighthouse")
    rec = read_rec(data / REC)
    stations, _ = stations_for_recording(rec, load_basestations(data / (REC + ".json")))
    refs = {d.name: d.reference for d in solve_file(data / REC, devices=a.devices, smooth=False).devices}
    print("device phase | valid | reference median / p95 mm, deg | against the first phase median / p95 mm, deg")
    for dev in a.devices:
        obj = object_from_config(dev, rec.devices[dev].config)
        meas = measurements_from_recording(rec, dev, stations)
        _, t_ref, T_ref = refs[dev]
        first, cpu = None, 0.0
        for ms in a.shifts_ms:
            cs = CycleSolver(obj, stations, short_recording_cfg(SolverConfig(cycle_s=CYCLE_S), meas[0]))
            c0 = time.process_time()
            sol, = solve_devices([(cs, meas)], origins=[meas[0][0] - CYCLE_S + ms * 1e-3])
            cpu += time.process_time() - c0
            c = compare_to_reference(sol, t_ref, T_ref)
            line = (f"{dev} +{ms:4.1f} ms | {sol.valid.mean():6.1%} | {c.median_mm:5.2f} / {c.p95_mm:6.2f} mm, "
                    f"{c.median_deg:.3f}")
            if first is None:
                first = sol
            else:
                dp, da = agreement(sol, first)
                line += f" | {np.median(dp) * 1e3:.2f} / {np.percentile(dp, 95) * 1e3:.2f} mm, {np.degrees(np.median(da)):.3f}"
            print(line, flush=True)
        s_rot, s_pos = fit_sigma(first)
        print(f"{dev}: per-cycle 1-sigma from the fit: {s_pos * 1e3:.2f} mm, {np.degrees(s_rot):.3f} deg (median); "
              f"solve CPU {cpu:.1f} s for {len(a.shifts_ms)} phases")


if __name__ == "__main__":
    main()
