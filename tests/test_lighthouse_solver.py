"""Lighthouse pose solving: synthetic angles with known poses, and the real recordings' references."""
from __future__ import annotations

import numpy as np
import pytest

from devices.lighthouse import lh1, lh2
from devices.lighthouse.basestation import BaseStation, load_basestations
from devices.lighthouse.model import TrackedObject
from devices.lighthouse.rec import read_rec
from devices.lighthouse.replay import (compare_to_reference, measurements_from_recording,
                                       solve_recording_device, stations_for_recording)
from devices.lighthouse.solver import CycleProblem, SolverConfig, solve_cycle, solve_measurements
from scanmap.geometry import T_from_pose7, invert, make_T, transform_points
from scipy.spatial.transform import Rotation


def _object(n=20, seed=0):
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return TrackedObject("SIM", "SIM", 0.06 * d, d, np.eye(4))


def _stations(gen):
    cal = np.zeros((2, 7))
    if gen == 2:
        cal[:] = [[0.0, -0.047, 0.15, 2.37, -0.0044, 0.48, -0.18], [-0.0074, 0.046, 0.33, 2.71, -0.0036, 0.97, -0.22]]
    else:
        cal[:, :5] = [[0.058, 0.0013, -0.0019, 2.89, 0.0047], [0.062, 0.0001, -0.0036, 0.024, -0.004]]
    out = []
    for k, (pos, yaw) in enumerate((([2.0, 0.0, 2.0], 90), ([-2.0, 0.5, 2.2], -90))):
        # station looks along its -z toward the origin, tilted down a bit
        R = Rotation.from_euler("zx", [yaw, 70], degrees=True).as_matrix()
        out.append(BaseStation(k, k, 0, make_T(R, np.array(pos, float)), cal.copy(), gen))
    return out


def _angles(obj, stations, T_world_obj, gen, noise, rng):
    lhs, sens, axes, angs = [], [], [], []
    p_world = transform_points(T_world_obj, obj.points)
    n_world = obj.normals @ T_world_obj[:3, :3].T
    for k, st in enumerate(stations):
        p = transform_points(st.T_lh_world, p_world)
        to_lh = st.T_world_lh[:3, 3] - p_world
        facing = np.einsum("ij,ij->i", n_world, to_lh) > 0
        for ax in (0, 1):
            f = lh2.reproject_axis if gen == 2 else lh1.reproject_axis
            a = f(p[facing], st.cal[ax], ax) + rng.normal(0, noise, facing.sum())
            idx = np.flatnonzero(facing)
            lhs += [k] * len(idx); sens += list(idx); axes += [ax] * len(idx); angs += list(a)
    return np.array(lhs), np.array(sens), np.array(axes), np.array(angs)


@pytest.mark.parametrize("gen", [1, 2])
def test_cold_start_recovers_pose_and_rejects_outlier(gen):
    rng = np.random.default_rng(gen)
    obj, stations = _object(), _stations(gen)
    T_true = make_T(Rotation.from_euler("xyz", [20, -35, 130], degrees=True).as_matrix(), np.array([0.3, 0.2, 1.1]))
    lh_i, s, ax, a = _angles(obj, stations, T_true, gen, 1e-4, rng)
    a[3] += 0.05                                          # one reflection-like outlier
    prob = CycleProblem(obj, stations, lh_i, s, ax, a)
    x, res, keep = solve_cycle(prob, stations, SolverConfig())
    assert x is not None
    T = make_T(Rotation.from_rotvec(x[:3]).as_matrix(), x[3:])
    assert np.linalg.norm(T[:3, 3] - T_true[:3, 3]) < 1e-3
    assert not keep[3] and keep.sum() >= len(a) - 2
    assert np.sqrt(np.mean(res ** 2)) < 3e-4


def test_moving_sequence_warm_start_and_quality():
    rng = np.random.default_rng(7)
    obj, stations = _object(24, 3), _stations(2)
    ts, lhs, ss, axs, angs, truth = [], [], [], [], [], []
    for i in range(30):
        t = i * 0.02
        T = make_T(Rotation.from_euler("z", 10 * t, degrees=True).as_matrix(), np.array([0.1 * t, 0.0, 1.0]))
        l, s, ax, a = _angles(obj, stations, T, 2, 2e-4, rng)
        ts += [t + 0.001 * np.arange(len(a)) / len(a)]; lhs += [l]; ss += [s]; axs += [ax]; angs += [a]
        truth.append(T)
    sol = solve_measurements(obj, stations, np.concatenate(ts), np.concatenate(lhs), np.concatenate(ss),
                             np.concatenate(axs), np.concatenate(angs), SolverConfig(cycle_s=0.02))
    assert len(sol) == 30 and sol.valid.all()
    err = np.linalg.norm(sol.T_world_obj[:, :3, 3] - np.array(truth)[:, :3, 3], axis=1)
    assert err.max() < 2e-3
    assert (sol.sensors >= 8).all() and (sol.stations == 2).all() and np.all(sol.rms_rad < 1e-3)


def test_too_few_measurements_gives_invalid_not_error():
    obj, stations = _object(), _stations(2)
    sol = solve_measurements(obj, stations, np.array([0.0, 0.001]), np.array([0, 0]), np.array([1, 2]),
                             np.array([0, 1]), np.array([0.1, 0.2]))
    assert len(sol) == 1 and not sol.valid[0]


def _window(rec, dev, stations, t0, t1):
    t, l, s, ax, a = measurements_from_recording(rec, dev, stations)
    m = (t >= t0) & (t < t1)
    return t[m], l[m], s[m], ax[m], a[m]


def _t20_against_reference(rec, stations, t0, t1, reference, *cfg):
    """Solve the T20 tracker over [t0, t1] s and compare with the recording's own poses of kind `reference`."""
    from devices.lighthouse.model import object_from_config

    obj = object_from_config("T20", rec.devices["T20"].config)
    sol = solve_measurements(obj, stations, *_window(rec, "T20", stations, t0, t1), *cfg)
    t_ref, T_ref = rec.devices["T20"].poses(reference)
    return compare_to_reference(sol, t_ref, T_ref, settle_s=0.5)


def test_haagh_tracker_matches_external_pose(lh):
    rec = read_rec(lh / "haagh-tracking.rec.gz")
    stations, src = stations_for_recording(rec, load_basestations(lh / "haagh-tracking.rec.gz.json"))
    assert "previous_LH8" in src and "previous_LH2" in src
    c = _t20_against_reference(rec, stations, 2.0, 5.0, "EXTERNAL_POSE")
    assert c.n > 80
    assert c.median_mm <= 5 and c.p95_mm <= 20


def test_lh1_tracker_matches_libsurvive_pose(lh):
    rec = read_rec(lh / "lh1_test_cal.rec.gz")
    stations, _ = stations_for_recording(rec, load_basestations(lh / "lh1_test_cal.rec.gz.json"))
    assert all(b.gen == 1 for b in stations)
    c = _t20_against_reference(rec, stations, 6.4, 10.4, "POSE", SolverConfig(cycle_s=1 / 30))
    assert c.n > 50
    assert c.median_mm <= 5 and c.p95_mm <= 20


def test_imu_fusion_gyro_frame_and_stationary_stream(lh):
    from scipy.spatial.transform import Rotation as Rot

    from devices.lighthouse.imu import device_to_host_time, fuse_imu, gyro_in_pose_frame
    rec = read_rec(lh / "haagh-tracking.rec.gz")
    stations, _ = stations_for_recording(rec, load_basestations(lh / "haagh-tracking.rec.gz.json"))
    d = rec.devices["KN1"]                                   # a controller swung around: rotations to compare
    obj, sol = solve_recording_device(rec, "KN1", stations)
    imu = d.table("i")
    t_imu = device_to_host_time(imu["timecode"], imu["t"])
    w = gyro_in_pose_frame(d.config, np.stack([imu["gx"], imu["gy"], imu["gz"]], 1))
    v = np.flatnonzero(sol.valid)
    R = Rot.from_matrix(sol.T_world_obj[v][:, :3, :3])
    diffs, flipped = [], []
    for i in range(0, len(v) - 10, 10):
        light = (R[i].inv() * R[i + 10]).as_rotvec()
        m = (t_imu >= sol.t[v[i]]) & (t_imu < sol.t[v[i + 10]])
        if np.linalg.norm(light) < 0.1 or m.sum() < 5:
            continue
        g = Rot.identity()
        for ww, dt in zip(w[m], np.r_[np.diff(t_imu[m]), np.diff(t_imu[m])[-1:]]):
            g = g * Rot.from_rotvec(ww * dt)
        diffs.append(np.linalg.norm(light - g.as_rotvec()))
        flipped.append(np.linalg.norm(light + g.as_rotvec()))
    assert len(diffs) > 10 and np.median(diffs) < 0.15 < np.median(flipped)
    # stationary tracker: the IMU-rate stream stays on the light poses
    d = rec.devices["T20"]
    obj, sol = solve_recording_device(rec, "T20", stations)
    imu = d.table("i")
    sel = slice(2000, 5000)
    t_imu = device_to_host_time(imu["timecode"], imu["t"])[sel]
    w = gyro_in_pose_frame(d.config, np.stack([imu["gx"], imu["gy"], imu["gz"]], 1)[sel])
    t, T, ok = fuse_imu(sol, t_imu, w)
    assert ok.mean() > 0.95
    p_light = np.median(sol.T_world_obj[sol.valid][:, :3, 3], axis=0)
    assert np.all(np.linalg.norm(T[ok][:, :3, 3] - p_light, axis=1) < 0.01)
