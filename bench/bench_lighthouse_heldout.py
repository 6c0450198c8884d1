"""Held-out light: do the IMU-fused poses predict sweeps the fusion did not see better than the light-only ones?

Run: PYTHONPATH=. python bench/bench_lighthouse_heldout.py [--data DIR] [--every 5] [--acc-noise Q]

Per device of each shared recording with an IMU: every `every`-th valid cycle (`folds` offsets of it) is left out
of the fusion; its pose is predicted from the rest, the same orientation for both (the gyro-fused orientations of the
others carried by the gyro, `imu.imu_rate_poses`), the position either the cubic Hermite curve through the
neighbouring light positions (what `lighthouse solve --imu` gives between fixes: `hermite`) or the accelerometer-fused
smoother (`accel.fuse_positions`: `accel`); `light` is the cycle's own light-only fit (the floor). Figures: the median
over the left-out cycles of their light rms (mrad, every angle of the cycle) under each pose, and the share of cycles
where `accel` fits better than `hermite`, and `ex_h`, `ex_a` the median of what each prediction adds to the
cycle's own-fit rms, sqrt(rms^2 - own^2) (mrad: the prediction's own error, without the cycle's noise). Beside them the in-sample figures of the full fusion (all cycles): the
light rms of light-only / gyro-fused / accel-fused poses and, where the recording carries libsurvive's reference, the
agreement median / p95 mm of gyro-fused and accel-fused poses (reference on the device clock, as
bench_lighthouse_accuracy).
"""
from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import numpy as np

from devices.lighthouse.accel import AccelConfig, fuse_positions
from devices.lighthouse.imu import imu_rate_poses
from devices.lighthouse.offline import _rec_imu, _reference
from devices.lighthouse.replay import (compare_to_reference, measurements_from_recording, solvable_devices,
                                       solve_recording_device)
from devices.lighthouse.smooth import smooth_poses

CASES = ["haagh-tracking.rec.gz", "lh1_test_cal.rec.gz", "lh2_test_cal.rec.gz", "index-yank-up-down.rec.gz"]


def cycle_rms(obj, stations, meas, cycle_s: float, t_q: np.ndarray, T_q: np.ndarray) -> np.ndarray:
    """(m,) rms angle residual (rad) of the cycle nearest each query time under the query poses (NaN pose: NaN)."""
    from scipy.spatial.transform import Rotation
    from devices.lighthouse.solver import CycleProblem, CycleSolver, SolverConfig, cycle_bounds
    cs = CycleSolver(obj, stations, SolverConfig(cycle_s=cycle_s))
    t, lh, s, ax, ang = cs.filter(*meas)
    starts = cycle_bounds(t, cycle_s)
    ends = np.r_[starts[1:], len(t)]
    tc = np.array([np.median(t[a:b]) for a, b in zip(starts, ends)])
    out = np.full(len(t_q), np.nan)
    for q, (tq, Tq) in enumerate(zip(t_q, T_q)):
        i = int(np.argmin(np.abs(tc - tq)))
        if abs(tc[i] - tq) > 1e-3 or not np.isfinite(Tq).all():
            continue
        a, b = starts[i], ends[i]
        prob = CycleProblem(obj, stations, lh[a:b], s[a:b], ax[a:b], ang[a:b], cs.arrays)
        x = np.r_[Rotation.from_matrix(Tq[:3, :3]).as_rotvec(), Tq[:3, 3]]
        out[q] = float(np.sqrt(np.mean(prob.residual(x) ** 2)))
    return out


def _hermite_at(sol, t_imu, omega, t_q):
    """Poses (m,4,4) at `t_q` from imu_rate_poses on the IMU samples with the query times merged in."""
    tm = np.r_[t_imu, t_q]
    o = np.argsort(tm, kind="stable")
    j = np.clip(np.searchsorted(t_imu, tm[o], side="left"), 0, len(t_imu) - 1)
    _, T, ok = imu_rate_poses(sol, tm[o], omega[j], 0.1)
    T[~ok] = np.nan
    back = np.empty(len(o), int)
    back[o] = np.arange(len(o))
    return T[back[len(t_imu):]]


def heldout(obj, stations, meas, sol, imu, acc, cfg, every: int, fold: int, cyc: float):
    """(light, hermite, accel) held-out rms (k,) each of one fold."""
    t_imu, omega, sat = imu
    v = np.flatnonzero(sol.valid)
    h = v[fold::every]
    sol_h = replace(sol, valid=sol.valid.copy())
    sol_h.valid[h] = False
    sm = smooth_poses(sol_h, t_imu, omega, saturated=sat)
    sol_s = replace(sol_h, T_world_obj=sm.T_world_obj)
    w = omega * sm.gyro_factor - sm.bias
    fz = fuse_positions(sol_s, t_imu, w, acc[0], acc[1], bad=sat | acc[2], cfg=cfg, extra_t=sol.t[h])
    Th = _hermite_at(sol_s, t_imu, w, sol.t[h])
    r_l = cycle_rms(obj, stations, meas, cyc, sol.t[h], sol.T_world_obj[h])
    r_h = cycle_rms(obj, stations, meas, cyc, sol.t[h], Th)
    r_a = cycle_rms(obj, stations, meas, cyc, sol.t[h], fz.extra_T)
    return r_l, r_h, r_a, fz


def _excess(r: np.ndarray, r_own: np.ndarray) -> float:
    """Median (mrad) of what a predicted pose adds to a cycle's own-fit rms: sqrt(max(r^2 - r_own^2, 0))."""
    return float(np.median(np.sqrt(np.maximum(r ** 2 - r_own ** 2, 0)))) * 1e3


def _row(name, dev, d, stations, rec, a, cfg):
    from devices.lighthouse.offline import _rec_acc
    imu, acc = _rec_imu(d, "head"), _rec_acc(d, "head")
    if imu is None or acc is None:
        return None
    if a.imu_shift_ms:                  # the IMU's samples taken this much later than their time codes say
        imu = (imu[0] + a.imu_shift_ms * 1e-3,) + tuple(imu[1:])
    obj, sol = solve_recording_device(rec, dev, stations)
    meas = measurements_from_recording(rec, dev, stations)
    cyc = 0.02 if all(b.gen == 2 for b in stations) else 1 / 30
    res = [heldout(obj, stations, meas, sol, imu, acc, cfg, a.every, f, cyc) for f in range(a.folds)]
    r_l, r_h, r_a = (np.concatenate([r[k] for r in res]) for k in range(3))
    ok = np.isfinite(r_h) & np.isfinite(r_a)
    # the full fusion, in sample
    sm = smooth_poses(sol, imu[0], imu[1], saturated=imu[2])
    sol_s = replace(sol, T_world_obj=sm.T_world_obj)
    fz = fuse_positions(sol_s, imu[0], imu[1] * sm.gyro_factor - sm.bias, acc[0], acc[1], bad=imu[2] | acc[2], cfg=cfg)
    u = fz.used
    ins = [np.nanmedian(cycle_rms(obj, stations, meas, cyc, sol.t[u], T[u])) * 1e3
           for T in (sol.T_world_obj, sm.T_world_obj, fz.T_world_obj)]
    agree = ""
    ref = _reference(d)
    if ref is not None:
        keep = sol.t >= ref[1].min()
        cs = [compare_to_reference(replace(sol, T_world_obj=T).select(keep), ref[1], ref[2], settle_s=1.0)
              for T in (sm.T_world_obj, fz.T_world_obj)]
        agree = f" {cs[0].median_mm:6.2f}/{cs[0].p95_mm:6.2f} {cs[1].median_mm:6.2f}/{cs[1].p95_mm:6.2f}"
    return (f"{name:26s} {dev:4s} {ok.sum():5d} {np.median(r_l[ok]) * 1e3:7.3f} {np.median(r_h[ok]) * 1e3:8.3f} "
            f"{np.median(r_a[ok]) * 1e3:7.3f} {np.mean(r_a[ok] < r_h[ok]):6.1%} "
            f"{_excess(r_h[ok], r_l[ok]):6.3f} {_excess(r_a[ok], r_l[ok]):6.3f}   "
            f"{ins[0]:6.3f} {ins[1]:6.3f} {ins[2]:6.3f}  {u.mean():6.1%} {np.linalg.norm(fz.gravity):6.3f} "
            f"{np.round(fz.bias, 2)} {fz.consistency:5.2f} {fz.link_consistency:5.2f}{agree} {fz.refused[:40]}")


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default="/work/shared/data/lighthouse")
    ap.add_argument("--every", type=int, default=5, help="leave out every N-th valid cycle")
    ap.add_argument("--folds", type=int, default=2, help="how many of the N offsets to run")
    ap.add_argument("--acc-noise", type=float, default=AccelConfig.acc_noise)
    ap.add_argument("--only", default="", help="only recordings whose name contains this")
    ap.add_argument("--imu-shift-ms", type=float, default=0.0, help="shift the IMU samples' times by this much")
    a = ap.parse_args()
    cfg = AccelConfig(acc_noise=a.acc_noise)
    print(f"{'recording':26s} {'dev':4s} {'n_out':>5s} {'light':>7s} {'hermite':>8s} {'accel':>7s} {'better':>6s} {'ex_h':>6s} {'ex_a':>6s}   "
          f"{'in: li':>6s} {'gyro':>6s} {'accel':>6s}  {'used':>6s} {'|g|':>6s} bias  cons  link  agree gyro / accel")
    for name in CASES:
        if a.only not in name:
            continue
        rec, stations, _, devs = solvable_devices(Path(a.data) / name)
        for dev, d in devs:
            row = _row(name, dev, d, stations, rec, a, cfg)
            if row:
                print(row, flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
