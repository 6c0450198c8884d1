"""What the recordings' libsurvive references are made of: their time base and their offset on still objects.

Real recordings from ../shared/data/lighthouse (libsurvive's own regression data).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from devices.lighthouse.basestation import load_basestations
from devices.lighthouse.imu import device_to_host_time
from devices.lighthouse.model import pose_frame
from devices.lighthouse.rec import read_rec
from devices.lighthouse.replay import (compare_to_reference, reference_device_times, solve_recording_device,
                                       stations_for_recording)
from scanmap.geometry import interpolate_poses, invert

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "lighthouse"
if not DATA.exists():
    DATA = Path("/work/shared/data/lighthouse")
G = 9.80665


def _rec(name: str):
    f = DATA / name
    if not f.exists():
        pytest.skip(f"{f} not available")
    return read_rec(f)


def test_reference_samples_take_the_device_time_of_their_trigger_line():
    rec = _rec("haagh-tracking.rec.gz")
    d = rec.devices["KN1"]
    t_ref, _ = d.poses("EXTERNAL_POSE")
    t_dev = reference_device_times(d, t_ref)
    # every sample follows a data line at its host time, which the device took a few ms before
    late = t_ref - t_dev
    assert np.all(late >= 0) and np.all(late < 0.03)
    assert 0.002 < np.median(late) < 0.008
    assert np.count_nonzero(late > 0) > 0.95 * len(late)
    # a time no data line has is kept
    assert reference_device_times(d, np.array([1234.5]))[0] == 1234.5


def _accel_in_pose_frame(cfg: dict, raw: np.ndarray) -> np.ndarray:
    """(n,3) specific force in g in the head frame; controller scale 2/8192 g per count (IMU_SCALES mode 0)."""
    imu = cfg.get("imu", {})
    a = raw * (2 / 8192) * np.asarray(imu.get("acc_scale", [1, 1, 1]), float) - np.asarray(imu.get("acc_bias", [0, 0, 0]), float) * 1e-3
    R_head_imu = (invert(pose_frame(cfg, "head")) @ pose_frame(cfg, "imu"))[:3, :3]
    return a @ R_head_imu.T


def test_still_reference_is_pulled_along_the_accelerometer_residual():
    """lh2: the object lies still; libsurvive's POSE (use-imu, use-kalman) sits 3.3 mm from the light's pose, along
    the accelerometer's residual (what is left of the measured specific force after gravity, 0.17 m/s^2 here),
    with a gain of about 0.02 s^2 (lh1's HMD and T20 give 0.022 and 0.020). The light-only poses use no
    accelerometer, so the offset is the reference's."""
    rec = _rec("lh2_test_cal.rec.gz")
    f = DATA / "lh2_test_cal.rec.gz"
    stations, _ = stations_for_recording(rec, load_basestations(str(f) + ".json"))
    d = rec.devices["T20"]
    t_ref, T_ref = d.poses("POSE")
    _, sol = solve_recording_device(rec, "T20", stations)
    c = compare_to_reference(sol.select(sol.t >= t_ref[0]), t_ref, T_ref)
    assert 2.5 < c.median_mm < 4.5
    v = np.flatnonzero(sol.valid)
    v = v[(sol.t[v] > t_ref[0] + 1.0) & (sol.t[v] < t_ref[-1])]
    tab = d.table("i")
    t_imu = device_to_host_time(tab["timecode"], tab["t"])
    a_head = _accel_in_pose_frame(d.config, np.stack([tab["ax"], tab["ay"], tab["az"]], 1))
    a_i = np.stack([np.interp(sol.t[v], t_imu, a_head[:, k]) for k in range(3)], 1)
    T = sol.T_world_obj[v]
    a_res = np.median((np.einsum("nij,nj->ni", T[:, :3, :3], a_i) - [0, 0, 1]) * G, axis=0)
    # the still object's world frame has z up (libsurvive's calibration levels it with the accelerometer)
    assert 0.1 < np.linalg.norm(a_res) < 0.3
    off = np.median(interpolate_poses(t_ref, T_ref, sol.t[v])[:, :3, 3] - T[:, :3, 3], axis=0)
    cos = off @ a_res / np.linalg.norm(off) / np.linalg.norm(a_res)
    gain = off @ a_res / (a_res @ a_res)
    assert cos > 0.95
    assert 0.012 < gain < 0.03
    # without the part along it, the reference would sit ~1 mm from the light's pose
    assert np.linalg.norm(off - gain * a_res) < 1.5e-3


def test_gyro_range_from_the_reported_mode_else_the_device_class():
    from devices.lighthouse.imu import gyro_lsb_rad
    deg = lambda lsb: np.degrees(lsb) * 32768
    assert deg(gyro_lsb_rad({"device_class": "controller"}, 1)) == pytest.approx(500)
    assert deg(gyro_lsb_rad({"device_class": "hmd"}, 3)) == pytest.approx(2000)
    assert deg(gyro_lsb_rad({"device_class": "hmd"})) == pytest.approx(500)
    for bad in (None, float("nan"), 7, -1, "x", 1e300):
        assert deg(gyro_lsb_rad({"device_class": "controller"}, bad)) == pytest.approx(2000)
    # lh1's HMD (no IMU_SCALES line): libsurvive's own calibrated gyro (`I` lines) is the raw counts at 500 deg/s
    rec = _rec("lh1_test_cal.rec.gz")
    d = rec.devices["HMD"]
    raw, cal = d.table("i"), d.table("I")
    n = min(len(raw["t"]), len(cal["t"]))
    g = np.stack([raw["gx"], raw["gy"], raw["gz"]], 1)[:n]
    G = np.stack([cal["gx"], cal["gy"], cal["gz"]], 1)[:n]
    m = np.abs(g) > 20
    assert m.sum() > 100
    assert np.median(G[m] / g[m]) == pytest.approx(gyro_lsb_rad(d.config), rel=0.01)


def test_reference_lag_sign_and_size_on_a_synthetic_swing():
    from devices.lighthouse.replay import reference_lag
    from devices.lighthouse.solver import PoseSolution
    t = np.arange(0, 4, 0.02)
    p = lambda tt: np.stack([0.3 * np.sin(3 * tt), 0.2 * np.cos(2 * tt), 0.1 * tt], 1)   # up to ~1 m/s
    T = np.tile(np.eye(4), (len(t), 1, 1))
    T[:, :3, 3] = p(t)
    z = np.zeros(len(t))
    sol = PoseSolution(t, T, np.ones(len(t), bool), z, z, z, z, z)
    t_ref = np.arange(-0.1, 4.1, 0.004)
    for lag in (0.0, 0.01, -0.005):
        T_ref = np.tile(np.eye(4), (len(t_ref), 1, 1))
        T_ref[:, :3, 3] = p(t_ref - lag)          # the reference shows each pose `lag` seconds late
        assert reference_lag(sol, t_ref, T_ref) == pytest.approx(lag, abs=1e-3)
    assert np.isnan(reference_lag(sol, t_ref, T_ref, min_speed=10.0))   # nothing that fast


def test_imu_range_modes_from_feature_report_0x01():
    from devices.lighthouse.imu import gyro_lsb_rad
    from devices.lighthouse.reports import DeviceStream
    st = DeviceStream(name="X")
    for junk in (b"", b"\x01", b"\x01\x03"):
        st.handle_feature(junk)
    assert st.imu_scale_modes is None
    st.handle_feature(bytes([1, 1, 1, 0, 0]))
    assert st.imu_scale_modes == (1, 1)
    assert np.degrees(gyro_lsb_rad({}, st.imu_scale_modes[0])) * 32768 == pytest.approx(500)
    f = DATA / "tracker-gen2-buttons.pcap.gz"
    if not f.exists():
        pytest.skip(f"{f} not available")
    from devices.lighthouse.pcap import replay_pcap
    streams = [s for s in replay_pcap(f).devices.values() if s.imu]
    # the tracker behind the Watchman dongle answers 03 02: 2000 deg/s, 8 g
    assert [s.imu_scale_modes for s in streams] == [(3, 2)]


def test_the_light_puts_kn1s_reference_earlier_than_its_stamps():
    """haagh KN1 (swung fast): on the cycles moving faster than 0.3 m/s the sweeps fit the reference best
    10-15 ms before its line times (4.3 ms of it the stamp, the rest its filter), and even there about 2x worse
    than the light-only poses; slow cycles do not care."""
    from devices.lighthouse.model import object_from_config
    from devices.lighthouse.replay import measurements_from_recording, reference_residuals
    from devices.lighthouse.solver import solve_measurements
    rec = _rec("haagh-tracking.rec.gz")
    f = DATA / "haagh-tracking.rec.gz"
    stations, _ = stations_for_recording(rec, load_basestations(str(f) + ".json"))
    d = rec.devices["KN1"]
    obj = object_from_config("KN1", d.config)
    meas = measurements_from_recording(rec, "KN1", stations)
    m = (meas[0] >= 4.5) & (meas[0] < 9.0)           # the swings around 5.2-8.4 s
    meas = tuple(a[m] for a in meas)
    sol = solve_measurements(obj, stations, *meas)
    v = np.flatnonzero(sol.valid)
    speed = np.linalg.norm(np.gradient(sol.T_world_obj[v][:, :3, 3], sol.t[v], axis=0), axis=1)
    t_ref, T_ref = d.poses("EXTERNAL_POSE")
    rms = {sh: reference_residuals(obj, stations, meas, t_ref + sh, T_ref, 0.02) for sh in (0.0, -0.012)}
    tc = rms[0.0][0]
    fast = np.interp(tc, sol.t[v], speed) > 0.3
    assert fast.sum() > 40
    r0, r12 = (np.nanmedian(rms[sh][1][fast]) for sh in (0.0, -0.012))
    assert r12 < 0.8 * r0, (r0, r12)                  # 4.5 against 6.6 mrad
    _, ours = reference_residuals(obj, stations, meas, sol.t[v], sol.T_world_obj[v], 0.02)
    assert np.nanmedian(ours[fast]) < 0.65 * r12      # 2.1 against 4.5 mrad


def test_reference_device_times_skip_damaged_timecodes():
    import warnings
    from devices.lighthouse.rec import RecDevice
    y = {"t": np.array([0.0, 0.1, 0.2, 0.3]), "timecode": np.array([np.nan, 1e30, -5, np.inf]),
         "channel": np.zeros(4), "ootx": np.zeros(4), "gen": np.zeros(4)}
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        t = reference_device_times(RecDevice("X", events={"Y": y}), np.array([0.1, 0.25]))
    assert np.array_equal(t, [0.1, 0.25])      # nothing to map them with: kept


@pytest.mark.parametrize("name,dev,kind", [("haagh-tracking.rec.gz", "KN1", "EXTERNAL_POSE"),
                                           ("index-yank-up-down.rec.gz", "T20", "POSE")])
def test_reference_leaves_the_light_after_the_imu_clips(name, dev, kind):
    """libsurvive's reference (its filter integrates the IMU) misfits the sweeps within 0.5 s after an IMU sample at
    full scale (KN1: 8 g / 2000 deg/s; index-yank's HMD: 4 g at 3.93-4.00 s) far more than elsewhere."""
    from devices.lighthouse.offline import _rec_acc, _rec_imu
    from devices.lighthouse.replay import after_clipping, measurements_from_recording, reference_residuals
    from devices.lighthouse.model import object_from_config
    rec = _rec(name)
    d = rec.devices[dev]
    t_imu, _, gyro_clip = _rec_imu(d, "head")
    _, _, acc_clip = _rec_acc(d, "head")
    clipped = gyro_clip | acc_clip
    assert clipped.sum() > 50
    stations, _ = stations_for_recording(rec, load_basestations(str(DATA / name) + ".json"))
    t_ref, T_ref = d.poses(kind)
    meas = measurements_from_recording(rec, dev, stations)
    tc, rms = reference_residuals(object_from_config(dev, d.config), stations, meas,
                                  reference_device_times(d, t_ref), T_ref, 0.02)
    win = after_clipping(t_imu, clipped, tc)
    ok = np.isfinite(rms)
    inside, outside = np.median(rms[win & ok]), np.median(rms[~win & ok])
    assert (win & ok).sum() > 50 and inside > 5 * outside and outside < 0.003, (inside, outside)


@pytest.mark.parametrize("dev", ["HMD", "T20"])
def test_lh1_reference_offset_is_libsurvives_accelerometer_residual(dev):
    """lh1 (both devices lie still): libsurvive's POSE sits ~4 mm from the light's pose. The offset points along what
    libsurvive's own calibrated accelerometer (its `I` lines, g) leaves after gravity in the light's orientation
    (0.19 m/s^2), with a gain of ~0.02 s^2 (HMD 22, T20 20 mm per m/s^2; lh2's T20 19): its filter (use-imu) takes
    the residual as an acceleration. Without the part along it, the reference sits < 1 mm from the light (0.68,
    0.74 mm): the miss is the reference's, not the light's."""
    rec = _rec("lh1_test_cal.rec.gz")
    stations, _ = stations_for_recording(rec, load_basestations(str(DATA / "lh1_test_cal.rec.gz") + ".json"))
    d = rec.devices[dev]
    t_ref, T_ref = d.poses("POSE")
    _, sol = solve_recording_device(rec, dev, stations)
    v = np.flatnonzero(sol.valid)
    v = v[(sol.t[v] > t_ref[0] + 1.0) & (sol.t[v] < t_ref[-1])]
    tab = d.table("I")
    t_imu = device_to_host_time(tab["timecode"], tab["t"])
    R_head_imu = (invert(pose_frame(d.config, "head")) @ pose_frame(d.config, "imu"))[:3, :3]
    a_head = np.stack([tab["ax"], tab["ay"], tab["az"]], 1) @ R_head_imu.T
    a_i = np.stack([np.interp(sol.t[v], t_imu, a_head[:, k]) for k in range(3)], 1)
    T = sol.T_world_obj[v]
    a_res = np.median((np.einsum("nij,nj->ni", T[:, :3, :3], a_i) - [0, 0, 1]) * G, axis=0)
    off = np.median(interpolate_poses(t_ref, T_ref, sol.t[v])[:, :3, 3] - T[:, :3, 3], axis=0)
    assert 3e-3 < np.linalg.norm(off) < 5.5e-3
    assert 0.1 < np.linalg.norm(a_res) < 0.3
    assert off @ a_res / np.linalg.norm(off) / np.linalg.norm(a_res) > 0.95
    gain = off @ a_res / (a_res @ a_res)
    assert 0.015 < gain < 0.028
    assert np.linalg.norm(off - gain * a_res) < 1.2e-3


def test_kn1s_slow_offset_is_where_its_reference_misfits_the_sweeps():
    """haagh KN1 outside the half-seconds after an IMU clip and slower than 0.1 m/s (neither the clipping nor the
    timing): the light-only poses sit 4.3 mm (median) from the EXTERNAL_POSE reference, against 1.0-1.5 mm for KN0
    and T20. Cycle by cycle the offset follows how much worse the sweeps fit the reference than our pose (correlation
    0.89): where the reference fits them as well (excess < 0.1 mrad) the two agree to ~1 mm, where it misfits them
    by > 1 mrad they are ~9 mm apart (2.7 mm below 0.3 mrad). The reference leaves the light there; our poses follow it."""
    from devices.lighthouse.model import object_from_config
    from devices.lighthouse.offline import _rec_acc, _rec_imu
    from devices.lighthouse.replay import after_clipping, measurements_from_recording, reference_residuals
    from devices.lighthouse.solver import solve_measurements
    rec = _rec("haagh-tracking.rec.gz")
    stations, _ = stations_for_recording(rec, load_basestations(str(DATA / "haagh-tracking.rec.gz") + ".json"))
    d = rec.devices["KN1"]
    obj = object_from_config("KN1", d.config)
    meas = measurements_from_recording(rec, "KN1", stations)
    sol = solve_measurements(obj, stations, *meas)
    t_ref, T_ref = d.poses("EXTERNAL_POSE")
    t_ref = reference_device_times(d, t_ref)
    _, rms_ref = reference_residuals(obj, stations, meas, t_ref, T_ref, 0.02)
    _, rms_ours = reference_residuals(obj, stations, meas, sol.t, sol.T_world_obj, 0.02)
    assert len(rms_ref) == len(sol.t)                   # (the same cycles)
    v = np.flatnonzero(sol.valid)
    v = v[(sol.t[v] > t_ref[0] + 1) & (sol.t[v] < t_ref[-1])]
    t, T = sol.t[v], sol.T_world_obj[v]
    t_imu, _, gyro_clip = _rec_imu(d, "head")
    _, _, acc_clip = _rec_acc(d, "head")
    speed = np.linalg.norm(np.gradient(T[:, :3, 3], t, axis=0), axis=1)
    excess = rms_ref[v] - rms_ours[v]
    slow = ~after_clipping(t_imu, gyro_clip | acc_clip, t) & (speed < 0.1) & np.isfinite(excess)
    err = np.linalg.norm(interpolate_poses(t_ref, T_ref, t)[:, :3, 3] - T[:, :3, 3], axis=1)
    assert slow.sum() > 150
    assert 3e-3 < np.median(err[slow]) < 6e-3
    assert np.corrcoef(err[slow], excess[slow])[0, 1] > 0.7
    fits, misfits = slow & (excess < 0.3e-3), slow & (excess > 1e-3)
    assert fits.sum() > 30 and misfits.sum() > 30
    assert np.median(err[fits]) < 3.5e-3 and np.median(err[misfits]) > 6e-3                # 2.7 and 9.4 mm
    assert np.median(err[misfits]) > 2.5 * np.median(err[fits])
