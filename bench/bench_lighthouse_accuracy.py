"""Accuracy of the Lighthouse solver against the recordings' own reference poses, per device.

Run: PYTHONPATH=. /work/venv/bin/python bench/bench_lighthouse_accuracy.py [--data DIR]
Reference: EXTERNAL_POSE (haagh-tracking) or libsurvive's POSE (the others), interpolated at the
solved times; `smooth_*`: the same poses fused with the gyro (smooth.smooth_poses, what `lighthouse solve`
writes), `gyro_x` the gyro range factor it found, `smooth_rms` / `light_rms` the light's median residual per
cycle under the fused / light-only poses, all angles counted as for `ref_rms` (`rms_mrad` is the solver's own,
after its outlier rejection). Frame alignment: none is fitted; the solver uses the base-station poses the recording
itself gives (previous_LH<ch> / LH_POSE lines, the frame its references are in) and reports the
device's head frame, the frame libsurvive reports (libsurvive solves in the IMU frame and writes
head2world = imu2world * head2imu, src/poser.c). Time base: libsurvive stamps a pose with the host time of
the data line that triggered it (a few ms after the device took the data); the solved poses carry the
device's time, so the reference is put on the device's clock too (`replay.reference_device_times`;
`--line-time` compares with the line times as written). `lag_ms`: how far the reference trails the
light-only poses where they move faster than 0.3 m/s (`replay.reference_lag`). Poses count once settled: from 1 s after the
first valid solved pose that also has a reference around it. `rms_mrad` is the median angle
residual of the solved poses, `ref_rms` that of the same angles under the reference poses. `accel_*`: the
gyro-fused poses with their positions fused with the accelerometer too (accel.fuse_positions, what `lighthouse solve`
writes now); `noclip_*` the same leaving out the half-seconds after an IMU sample at full scale (`clip`: the share
of compared poses left out), where libsurvive's reference leaves the light (replay.after_clipping): an analysis
figure, not the target's.
"""
from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import numpy as np

from devices.lighthouse.accel import fuse_positions
from devices.lighthouse.offline import _rec_acc, _rec_imu
from devices.lighthouse.smooth import smooth_poses
from devices.lighthouse.replay import (after_clipping, compare_to_reference, measurements_from_recording, reference_device_times,
                                       reference_lag, reference_residuals, solvable_devices,
                                       solve_recording_device)

CASES = [("haagh-tracking.rec.gz", "EXTERNAL_POSE"), ("lh1_test_cal.rec.gz", "POSE"),
         ("lh2_test_cal.rec.gz", "POSE"), ("index-yank-up-down.rec.gz", "POSE")]


SPEED_BINS_MPS = (0.0, 0.05, 0.2, 0.5, 1.0, 2.0, np.inf)


def _by_speed(sol, T_world_obj: np.ndarray, t_ref: np.ndarray, T_ref: np.ndarray, settle_s: float) -> list[str]:
    """Lines of the agreement binned by the solved poses' own speed (m/s): a lag shows as error growing with it."""
    from scanmap.geometry import interpolate_poses, pose_error
    o = np.argsort(t_ref, kind="stable")
    t_ref, T_ref = t_ref[o], T_ref[o]
    v = np.flatnonzero(sol.valid)
    v = v[(sol.t[v] >= sol.t[v[0]] + settle_s) & (sol.t[v] > t_ref[0]) & (sol.t[v] < t_ref[-1])] if len(v) else v
    if len(v) < 3:
        return []
    t, T = sol.t[v], T_world_obj[v]
    speed = np.linalg.norm(np.gradient(T[:, :3, 3], t, axis=0), axis=1)
    dist, _ = pose_error(interpolate_poses(t_ref, T_ref, t), T)
    out = []
    for lo, hi in zip(SPEED_BINS_MPS[:-1], SPEED_BINS_MPS[1:]):
        m = (speed >= lo) & (speed < hi)
        if m.any():
            out.append(f"      speed {lo:4.2f}-{hi:4.2f} m/s: n {m.sum():4d}  median {np.median(dist[m]) * 1e3:7.2f} mm"
                       f"  p95 {np.percentile(dist[m], 95) * 1e3:7.2f} mm")
    return out


def _accel_columns(d, sol_v, sm, imu, t_ref, T_ref, settle: float) -> str:
    """The accelerometer-fused poses' agreement (median / p95 mm), and the same outside the half-seconds after
    an IMU sample at full scale (where the reference leaves the light: replay.after_clipping) with the share of
    compared poses that leaves out."""
    acc = _rec_acc(d, "head")
    if acc is None:
        return ""
    fz = fuse_positions(replace(sol_v, T_world_obj=sm.T_world_obj), imu[0], imu[1] * sm.gyro_factor - sm.bias,
                        acc[0], acc[1], bad=imu[2] | acc[2])
    sol_a = replace(sol_v, T_world_obj=fz.T_world_obj)
    ca = compare_to_reference(sol_a, t_ref, T_ref, settle_s=settle)
    clip = after_clipping(imu[0], imu[2] | acc[2], sol_v.t)
    co = compare_to_reference(replace(sol_a, valid=sol_a.valid & ~clip), t_ref, T_ref, settle_s=settle)
    return (f" {ca.median_mm:9.2f} {ca.p95_mm:9.2f} {co.median_mm:8.2f} {co.p95_mm:8.2f} "
            f"{1 - co.n / max(ca.n, 1):6.1%}{'  ' + fz.refused[:30] if fz.refused else ''}")


def _device(rec, dev: str, d, ref: str, stations, a) -> tuple[str, list[str]] | None:
    """The bench's line for one device (None: no reference or no light) and its by-speed lines."""
    t_ref, T_ref = d.poses(ref)
    if len(t_ref) < 2:
        return None
    if not a.line_time:
        t_ref = reference_device_times(d, t_ref)
    obj, sol = solve_recording_device(rec, dev, stations)
    # settle: from the first reference sample (libsurvive's own start-up) plus settle time
    keep = sol.t >= t_ref.min()
    sol_v = sol.select(keep)
    c = compare_to_reference(sol_v, t_ref, T_ref, settle_s=a.settle)
    imu = _rec_imu(d, "head")
    sm = smooth_poses(sol_v, imu[0], imu[1], saturated=imu[2]) if imu is not None else None
    cs = compare_to_reference(replace(sol_v, T_world_obj=sm.T_world_obj), t_ref, T_ref, settle_s=a.settle) \
        if sm is not None else None
    acc_cols = _accel_columns(d, sol_v, sm, imu, t_ref, T_ref, a.settle) if sm is not None else ""
    # the same light data under the reference poses: large where the reference is off
    meas = measurements_from_recording(rec, dev, stations)
    cyc = 0.02 if all(b.gen == 2 for b in stations) else 1 / 30
    _, ref_rms = reference_residuals(obj, stations, meas, t_ref, T_ref, cyc)
    smooth, lag = "", reference_lag(sol_v, t_ref, T_ref) * 1e3
    if cs is not None:
        u = sm.used
        _, sm_rms = reference_residuals(obj, stations, meas, sol_v.t[u], sm.T_world_obj[u], cyc)
        _, li_rms = reference_residuals(obj, stations, meas, sol_v.t[u], sm.T_light[u], cyc)
        smooth = (f" {cs.median_mm:10.2f} {cs.p95_mm:10.2f} {cs.median_deg:10.2f} {sm.gyro_factor:6.3g}"
                  f" {np.nanmedian(sm_rms) * 1e3:10.3f} {np.nanmedian(li_rms) * 1e3:9.3f}")
    bins = _by_speed(sol_v, sm.T_world_obj if sm is not None else sol_v.T_world_obj, t_ref, T_ref, a.settle) \
        if a.by_speed else []
    return (f"{rec.path.name:28s} {dev:6s} {ref:13s} {c.n:5d} {c.median_mm:9.2f} {c.p95_mm:7.2f} {c.max_mm:7.1f} "
            f"{c.median_deg:7.2f} {np.nanmedian(sol.rms_rad) * 1e3:8.3f} {np.nanmedian(ref_rms) * 1e3:7.3f} "
            f"{sol.valid.mean():6.1%}" + smooth + f" {lag:6.1f}" + acc_cols), bins


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default="/work/shared/data/lighthouse")
    ap.add_argument("--settle", type=float, default=1.0)
    ap.add_argument("--line-time", action="store_true", help="compare with the reference's line times as written")
    ap.add_argument("--by-speed", action="store_true", help="also the fused agreement binned by speed")
    a = ap.parse_args()
    print(f"{'recording':28s} {'device':6s} {'ref':13s} {'n':>5s} {'median_mm':>9s} {'p95_mm':>7s} "
          f"{'max_mm':>7s} {'med_deg':>7s} {'rms_mrad':>8s} {'ref_rms':>7s} {'valid':>6s} "
          f"{'smooth_med':>10s} {'smooth_p95':>10s} {'smooth_deg':>10s} {'gyro_x':>6s} {'smooth_rms':>10s} {'light_rms':>9s}"
          f" {'lag_ms':>6s} {'accel_med':>9s} {'accel_p95':>9s} {'noclip_m':>8s} {'noclip95':>8s} {'clip':>6s}")
    for name, ref in CASES:
        rec, stations, src, devs = solvable_devices(Path(a.data) / name)
        for dev, d in devs:
            row = _device(rec, dev, d, ref, stations, a)
            if row is not None:
                print(row[0])
                for line in row[1]:
                    print(line)
        print(f"   base-station poses: {src}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
