"""Calibration and tracker-check figures against known truth (issue 7), per seed.

    PYTHONPATH=. python bench/eval_calib.py handeye [--seeds 0 1 2 3 4]
    PYTHONPATH=. python bench/eval_calib.py tracker [--seeds 20]
    PYTHONPATH=. python bench/eval_calib.py camera-tracker WORKDIR [--seeds 0 1 2] [--frames 60] [--walk]
        [--config CT.toml]

handeye: 20 stations x 10 readings, tracker noise 0.3 mm / 0.05 deg per reading, clean and with one
outlier station (shifted 15 mm, or a jump during its last readings); then 6 stations x 1 reading,
closed forms against the refinement. tracker: jumps of 5-30 mm, spikes and frozen stretches in
simulated static and linear streams (jitter 0.1-1 mm), plus clean streams for false alarms.
camera-tracker: a rendered calibration recording per seed (tests/calib_sim.py; --walk: the
`scanmap simulate` hand-held walk instead), stored X off by 5 mm / 1 deg.
"""
from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))


def handeye(seeds):
    from calib_synth import handeye_samples
    from pipelines.calibration import handeye as he
    from scanmap import geometry as g
    from scanmap.config import HandEyeConfig

    def err(Xe, Ye, X, Y):
        a, b = g.pose_error(X, Xe)
        c, d = g.pose_error(Y, Ye)
        return {"X_mm": round(1e3 * a, 3), "X_deg": round(math.degrees(b), 4), "Y_mm": round(1e3 * c, 3),
                "Y_deg": round(math.degrees(d), 4)}
    rows = []
    for seed in seeds:
        for case, kw in (("clean", {}), ("outlier_station", {"outlier_station": 7}),
                         ("jump_during_reading", {"outlier_station": 7, "outlier_mode": "during"})):
            s, X, Y = handeye_samples(seed, n_stations=20, **kw)
            r = he.calibrate(he.average_stations(s), HandEyeConfig())
            rows.append({"seed": seed, "case": case, "stations": 20, **err(r.T_tool_tracker, r.T_base_vr, X, Y),
                         "outliers": [st for st, o in zip(r.station, r.outlier) if o]})
            print(json.dumps(rows[-1]))
    few = {m: [] for m in ("shah", "park", "tsai", "refined")}
    for seed in seeds:
        for k in range(4):
            s, X, Y = handeye_samples(100 + 10 * seed + k, n_stations=6, readings=1)
            st = he.average_stations(s)
            for m in ("shah", "park", "tsai"):
                e = err(*he.closed_form(st.T_base_tool, st.T_vr_tracker, m), X, Y)
                few[m].append(e["X_mm"] + e["Y_mm"])
            r = he.calibrate(st, HandEyeConfig(closed_form="shah", robust=False))
            e = err(r.T_tool_tracker, r.T_base_vr, X, Y)
            few["refined"].append(e["X_mm"] + e["Y_mm"])
    worst = {k: max(r[k] for r in rows) for k in ("X_mm", "X_deg", "Y_mm", "Y_deg")}
    print(json.dumps({"summary_20_stations_worst": worst,
                      "six_stations_mean_X_plus_Y_translation_mm": {k: round(float(np.mean(v)), 3) for k, v in few.items()},
                      "six_stations_cases": len(few["refined"])}))


def tracker(n):
    from calib_synth import tracker_stream
    from pipelines.tracker_check import check_poses
    from scanmap.config import TrackerCheckConfig

    def match(found, true, tol=0.05):
        return ([a for a in true if not any(abs(a - f) < tol for f in found)],
                [f for f in found if not any(abs(f - a) < tol for a in true)])
    for motion in ("static", "linear"):
        for jit in (0.1, 0.5, 1.0):
            tot = {"jumps": 0, "missed": 0, "false": 0, "frozen": 0, "frozen_missed": 0, "frozen_false": 0,
                   "clean_streams": 0, "clean_alarms": 0, "small_jumps_5_5.5mm": 0, "small_missed": 0}
            for seed in range(n):
                t, T, v, tr = tracker_stream(1000 + seed, duration_s=40, jitter_mm=jit, motion=motion, n_steps=6,
                                             n_spikes=3, n_frozen=2)
                r = check_poses(t, T, v, TrackerCheckConfig(), motion, 0.5)
                m, f = match([e.t_start for e in r.jumps], [a for a, _ in tr["steps"] + tr["spikes"]])
                fm, ff = match([e.t_start for e in r.frozen], [a for a, _ in tr["frozen"]], 0.02)
                tot["jumps"] += 9; tot["missed"] += len(m); tot["false"] += len(f)
                tot["frozen"] += 2; tot["frozen_missed"] += len(fm); tot["frozen_false"] += len(ff)
                t, T, v, tr = tracker_stream(3000 + seed, duration_s=40, jitter_mm=jit, motion=motion, n_steps=6,
                                             step_range_mm=(5.0, 5.5), n_spikes=3, spike_mm=(5.0, 5.5))
                r = check_poses(t, T, v, TrackerCheckConfig(), motion, 0.5)
                m, f = match([e.t_start for e in r.jumps], [a for a, _ in tr["steps"] + tr["spikes"]])
                tot["small_jumps_5_5.5mm"] += 9; tot["small_missed"] += len(m); tot["false"] += len(f)
                t, T, v, _ = tracker_stream(2000 + seed, duration_s=60, jitter_mm=jit, motion=motion, drift_mm=2.0)
                r = check_poses(t, T, v, TrackerCheckConfig(), motion, 0.5)
                tot["clean_streams"] += 1; tot["clean_alarms"] += len(r.jumps) + len(r.frozen)
            print(json.dumps({"motion": motion, "jitter_mm_3d_rms": jit, **tot}))


def camera_tracker(workdir, seeds, frames, walk, config=None):
    from calib_sim import calibration_session
    from scanmap import geometry as g

    workdir = Path(workdir)
    for seed in seeds:
        d = workdir / (f"walk{seed}" if walk else f"cal{seed}" + ("" if frames == 60 else f"_{frames}f"))
        t0 = time.monotonic()
        if walk:
            if not (d / "session" / "session.json").exists():
                subprocess.run([sys.executable, "-m", "scanmap", "simulate", str(d), "--seed", str(seed), "--frames",
                                str(frames), "--faults", "none", "--hand-eye-error-mm", "5", "--hand-eye-error-deg", "1",
                                "--quiet"], check=True, cwd=ROOT)
            truth = json.loads((d / "truth" / "truth.json").read_text())
            X, X_stored = np.array(truth["T_tracker_camera"]), np.array(truth["T_tracker_camera_stored"])
        else:
            f = d / "truth_X.json"
            if not f.exists():
                X, X_stored = calibration_session(d / "session", seed=seed, frames=frames)
                f.write_text(json.dumps({"T_tracker_camera": X.tolist(), "T_tracker_camera_stored": X_stored.tolist()}))
            tx = json.loads(f.read_text())
            X, X_stored = np.array(tx["T_tracker_camera"]), np.array(tx["T_tracker_camera_stored"])
        t1 = time.monotonic()
        out = d / "T.json"
        subprocess.run([sys.executable, "-m", "scanmap", "calibrate", "camera-tracker", str(d / "session"), "-o",
                        str(out)] + (["--config", config] if config else []), check=True, cwd=ROOT,
                       stderr=subprocess.DEVNULL)
        res = json.loads(out.read_text())
        e, a = g.pose_error(X, np.array(res["T_tracker_camera"]))
        e0, a0 = g.pose_error(X, X_stored)
        print(json.dumps({"seed": seed, "recording": "walk" if walk else "calibration motion", "frames": frames,
                          "error_mm": round(1e3 * e, 2), "error_deg": round(math.degrees(a), 3),
                          "stored_error_mm": round(1e3 * e0, 2), "stored_error_deg": round(math.degrees(a0), 3),
                          "sigma_mm": round(res["uncertainty"]["translation_mm"], 2),
                          "sigma_deg": round(res["uncertainty"]["rotation_deg"], 3), "pairs": res["pairs_used"],
                          "consistency_stored_mm": round(res["improvement"]["stored_mm"], 2),
                          "consistency_estimated_mm": round(res["improvement"]["estimated_mm"], 2),
                          "notes": res["notes"], "calibrate_s": round(time.monotonic() - t1, 1)}), flush=True)


def main() -> int:
    ap = argparse.ArgumentParser()
    sub = ap.add_subparsers(dest="what", required=True)
    p = sub.add_parser("handeye")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    p = sub.add_parser("tracker")
    p.add_argument("--seeds", type=int, default=20, help="streams per configuration")
    p = sub.add_parser("camera-tracker")
    p.add_argument("workdir")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--walk", action="store_true")
    p.add_argument("--config", help="TOML passed to `scanmap calibrate camera-tracker`")
    a = ap.parse_args()
    if a.what == "handeye":
        handeye(a.seeds)
    elif a.what == "tracker":
        tracker(a.seeds)
    else:
        camera_tracker(a.workdir, a.seeds, a.frames, a.walk, a.config)
    return 0


if __name__ == "__main__":
    sys.exit(main())
