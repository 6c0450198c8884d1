"""Accelerometer-fused positions (devices/lighthouse/accel.py): a synthetic swing and the shared recordings."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from devices.lighthouse.accel import AccelConfig, fuse_positions
from devices.lighthouse.imu import acc_lsb_ms2
from devices.lighthouse.solver import PoseSolution

LH = Path(__file__).resolve().parents[2] / "shared" / "data" / "lighthouse"
if not LH.exists():
    LH = Path("/work/shared/data/lighthouse")
ROOT = Path(__file__).resolve().parents[1]

G_WORLD = Rotation.from_rotvec([0.3, -0.2, 0.0]).apply([0, 0, -9.80665])   # the world is not level
R_POSE_IMU = Rotation.from_rotvec([0.1, 0.4, -0.2])
R_P_IMU = np.array([0.03, -0.05, 0.02])                                    # the IMU in the pose frame, m
BIAS = np.array([0.12, -0.06, 0.09])                                       # m/s^2, IMU frame


def _p_imu(t):
    """Position (n,3) and acceleration (n,3) of the IMU point: a swing of a few decimetres at ~0.3 Hz-0.5 Hz."""
    a = np.array([0.3, 0.2, 0.1])
    f = np.array([1.7, 1.1, 2.9])
    ph = np.array([0.0, 1.0, 0.5])
    p = a * np.sin(f * t[:, None] + ph)
    return p, -a * f ** 2 * np.sin(f * t[:, None] + ph)


def _scene(seconds=6.0, hz=1000.0, every=20, sigma_m=0.002, seed=3):
    """IMU samples (t, gyro in the pose frame, specific force in the IMU frame), the true pose-frame positions
    at the light cycles, and the light as a PoseSolution (true orientation, `sigma_m` position noise)."""
    t = np.arange(int(seconds * hz)) / hz
    w = np.stack([1.2 * np.sin(1.3 * t), 0.7 * np.cos(0.7 * t), 0.9 + 0.4 * np.sin(2.1 * t)], 1)
    R = [Rotation.identity()]
    for v in w[1:] / hz:                         # sample j's rate over the interval before it
        R.append(R[-1] * Rotation.from_rotvec(v))
    R_wp = Rotation.concatenate(R)
    R_wi = R_wp * R_POSE_IMU
    _, acc_mid = _p_imu(t - 0.5 / hz)            # what the interval before each sample averages
    f_imu = R_wi.inv().apply(acc_mid - G_WORLD) + BIAS
    p_imu, _ = _p_imu(t)
    p_pose = p_imu - R_wp.apply(R_P_IMU)
    idx = np.arange(10, len(t) - 10, every)
    rng = np.random.default_rng(seed)
    k = len(idx)
    T = np.tile(np.eye(4), (k, 1, 1))
    T[:, :3, :3] = R_wp[idx].as_matrix()
    T[:, :3, 3] = p_pose[idx] + rng.normal(0, sigma_m, (k, 3))
    rms, m = np.full(k, 1e-3), np.full(k, 40)
    s2 = 1e-6 * 40 / 34
    jtj = np.zeros((k, 6, 6))
    jtj[:, [0, 1, 2], [0, 1, 2]] = s2 / 1e-6
    jtj[:, [3, 4, 5], [3, 4, 5]] = s2 / sigma_m ** 2
    z = np.zeros(k, int)
    sol = PoseSolution(t[idx], T, np.ones(k, bool), rms, z + 20, m, z + 2, z, jtj=jtj)
    T_pose_imu = np.eye(4)
    T_pose_imu[:3, :3], T_pose_imu[:3, 3] = R_POSE_IMU.as_matrix(), R_P_IMU
    return (t, w, f_imu), p_pose[idx], sol, T_pose_imu


def _err_mm(T, truth):
    return np.sqrt(np.mean(np.sum((T[:, :3, 3] - truth) ** 2, axis=1))) * 1e3


def test_fusion_averages_light_noise_and_finds_bias_and_gravity():
    (t, w, f), truth, sol, T_pi = _scene()
    fz = fuse_positions(sol, t, w, f, T_pi)
    assert fz.refused == "" and fz.used.mean() > 0.95
    light, fused = _err_mm(sol.T_world_obj, truth), _err_mm(fz.T_world_obj, truth)
    assert fused < 0.5 * light, (light, fused)
    assert np.linalg.norm(fz.gravity - G_WORLD) < 0.05
    assert np.linalg.norm(fz.bias - BIAS) < 0.05
    # orientations are the light's, untouched
    assert np.allclose(fz.T_world_obj[:, :3, :3], sol.T_world_obj[:, :3, :3])


def test_poses_predicted_between_cycles_follow_the_motion():
    (t, w, f), truth, sol, T_pi = _scene()
    out = np.arange(3, len(sol.t) - 3, 4)        # cycles left out: predicted from the rest with the IMU
    keep = np.ones(len(sol.t), bool)
    keep[out] = False
    fz = fuse_positions(sol.select(keep), t, w, f, T_pi, extra_t=sol.t[out])
    err = np.linalg.norm(fz.extra_T[:, :3, 3] - truth[out], axis=1) * 1e3
    assert np.isfinite(err).all() and np.median(err) < 1.5      # the light's own noise is 2 mm per axis


def test_accelerometer_at_the_wrong_range_is_refused():
    (t, w, f), truth, sol, T_pi = _scene()
    fz = fuse_positions(sol, t, w, 2 * f, T_pi)                # read at twice its scale: gravity 19.6 m/s^2
    assert "contradicts" in fz.refused and not fz.used.any()
    assert np.array_equal(fz.T_world_obj, sol.T_world_obj)


def test_clipped_samples_cut_the_links_across_them():
    (t, w, f), truth, sol, T_pi = _scene()
    clip = (t > 2.0) & (t < 2.08)
    f2 = f.copy()
    f2[clip] = np.clip(f2[clip], -5, 5)                        # clipped at +-5 m/s^2 (gravity is 9.8)
    cut = fuse_positions(sol, t, w, f2, T_pi, bad=clip)
    inside = (sol.t > 2.0) & (sol.t < 2.08)                    # no link reaches them: the light's positions
    assert inside.sum() >= 3 and not cut.used[inside].any()
    assert np.array_equal(cut.T_world_obj[inside], sol.T_world_obj[inside])
    away = np.abs(sol.t - 2.04) > 0.2
    assert _err_mm(cut.T_world_obj[away], truth[away]) < 0.5 * _err_mm(sol.T_world_obj[away], truth[away])
    # not marked: the Huber weights still keep the links that contradict the light from pulling it far
    kept = fuse_positions(sol, t, w, f2, T_pi)
    near = np.abs(sol.t - 2.04) < 0.1
    assert np.abs(kept.T_world_obj[near, :3, 3] - truth[near]).max() < 0.005


def test_accelerometer_ranges_by_mode_and_class():
    assert acc_lsb_ms2({"device_class": "hmd"}) == pytest.approx(4 * 9.80665 / 32768)
    assert acc_lsb_ms2({"device_class": "controller"}) == pytest.approx(8 * 9.80665 / 32768)
    assert acc_lsb_ms2({"device_class": "hmd"}, 2) == pytest.approx(8 * 9.80665 / 32768)
    assert acc_lsb_ms2({}, float("nan")) == acc_lsb_ms2({})


@pytest.mark.skipif(not (LH / "index-yank-up-down.rec.gz").exists(), reason="shared data not present")
def test_index_yank_accelerometer_clips_where_the_reference_departs():
    """index-yank's Index HMD reads +-4 g (8192 counts at rest) and clips at 3.93-4.00 s and 4.73-4.80 s:
    the first of these is where libsurvive's reference (use-imu) leaves the light."""
    from devices.lighthouse.offline import _rec_acc
    from devices.lighthouse.rec import read_rec
    d = read_rec(LH / "index-yank-up-down.rec.gz").devices["T20"]
    acc, _, sat = _rec_acc(d, "head")
    t = d.table("i")["t"]
    assert np.median(np.linalg.norm(acc, axis=1)) == pytest.approx(9.81, rel=0.03)
    first = t[sat].min()
    assert 3.90 < first < 3.95
    assert sat[(t > 3.93) & (t < 4.0)].mean() > 0.8
    assert not sat[t < 3.9].any()


@pytest.mark.skipif(not (LH / "lh2_test_cal.rec.gz").exists(), reason="shared data not present")
def test_real_held_out_cycles_predicted_better_with_the_accelerometer():
    """lh2's tracker: every 5th cycle left out; the accelerometer-fused prediction adds less to the cycle's
    light residual than the Hermite curve through the neighbours (what `--imu` gave between fixes)."""
    spec = importlib.util.spec_from_file_location("bench_heldout", ROOT / "bench" / "bench_lighthouse_heldout.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    from devices.lighthouse.basestation import load_basestations
    from devices.lighthouse.offline import _rec_acc, _rec_imu
    from devices.lighthouse.rec import read_rec
    from devices.lighthouse.replay import measurements_from_recording, solve_recording_device, stations_for_recording
    f = LH / "lh2_test_cal.rec.gz"
    rec = read_rec(f)
    stations, _ = stations_for_recording(rec, load_basestations(str(f) + ".json"))
    d = rec.devices["T20"]
    obj, sol = solve_recording_device(rec, "T20", stations)
    meas = measurements_from_recording(rec, "T20", stations)
    r_l, r_h, r_a, fz = bench.heldout(obj, stations, meas, sol, _rec_imu(d, "head"), _rec_acc(d, "head"),
                                      AccelConfig(), 5, 0, 0.02)
    ok = np.isfinite(r_h) & np.isfinite(r_a)
    assert ok.sum() > 100 and fz.refused == ""
    assert np.linalg.norm(fz.gravity) == pytest.approx(9.81, rel=0.01)
    assert bench._excess(r_a[ok], r_l[ok]) < bench._excess(r_h[ok], r_l[ok])


def test_imu_rate_positions_follow_the_accelerometer_between_fixes():
    from devices.lighthouse.accel import accel_rate_poses
    from devices.lighthouse.imu import imu_rate_poses
    (t, w, f), truth, sol, T_pi = _scene(every=50)             # 20 Hz fixes: the curve has room to be wrong
    fz = fuse_positions(sol, t, w, f, T_pi)
    ta, Ta, oka = accel_rate_poses(sol, t, w, f, T_pi, fz)
    th, Th, okh = imu_rate_poses(sol, t, w)
    R_wp = Rotation.from_matrix(Ta[:, :3, :3])
    p_true = _p_imu(ta)[0] - R_wp.apply(R_P_IMU)
    m = oka & okh & (ta > sol.t[1]) & (ta < sol.t[-2])
    e_a = np.linalg.norm(Ta[m, :3, 3] - p_true[m], axis=1)
    e_h = np.linalg.norm(Th[m, :3, 3] - p_true[m], axis=1)
    assert np.median(e_a) < 0.6 * np.median(e_h), (np.median(e_a), np.median(e_h))
    # at the fixes themselves: the fused positions
    at = np.searchsorted(ta, sol.t[fz.used])
    hit = np.abs(ta[np.minimum(at, len(ta) - 1)] - sol.t[fz.used]) < 1e-9
    assert np.allclose(Ta[at[hit], :3, 3], fz.T_world_obj[fz.used][hit][:, :3, 3], atol=1e-6)


def test_imu_rate_positions_dead_reckoned_after_the_last_fix():
    from devices.lighthouse.accel import accel_rate_poses
    from devices.lighthouse.imu import imu_rate_poses
    (t, w, f), truth, sol, T_pi = _scene()
    sol = sol.select((sol.t < 2.0) | (sol.t > 2.3))             # an occlusion of 0.3 s
    fz = fuse_positions(sol, t, w, f, T_pi)
    ta, Ta, oka = accel_rate_poses(sol, t, w, f, T_pi, fz)
    th, Th, okh = imu_rate_poses(sol, t, w)                      # holds the last position
    gap = oka & (ta > 2.0) & (ta < 2.3)
    assert gap.sum() > 50 and np.array_equal(oka, okh)           # the same 0.1 s after the last fix
    p_true = _p_imu(ta)[0] - Rotation.from_matrix(Ta[:, :3, :3]).apply(R_P_IMU)
    e_a = np.linalg.norm(Ta[gap, :3, 3] - p_true[gap], axis=1).max()
    e_h = np.linalg.norm(Th[gap, :3, 3] - p_true[gap], axis=1).max()
    assert e_a < 0.008 and e_a < 0.2 * e_h, (e_a, e_h)          # 5 mm against 56 mm held


def test_long_recordings_are_solved_in_windows():
    from devices.lighthouse.accel import accel_rate_poses
    (t, w, f), truth, sol, T_pi = _scene()
    one = fuse_positions(sol, t, w, f, T_pi)
    win = fuse_positions(sol, t, w, f, T_pi, cfg=AccelConfig(window_s=2.0))      # three windows
    assert win.refused == "" and win.used.mean() > 0.95
    assert _err_mm(win.T_world_obj, truth) < 1.2 * _err_mm(one.T_world_obj, truth)
    assert np.linalg.norm(win.gravity - G_WORLD) < 0.3          # 2 s windows hold gravity and bias apart less well
    # the IMU-rate poses: the same whatever the block of nodes their integrals are formed over
    a = accel_rate_poses(sol, t, w, f, T_pi, win)
    b = accel_rate_poses(sol, t, w, f, T_pi, win, block=37)
    assert np.allclose(a[1], b[1], atol=1e-9) and np.array_equal(a[2], b[2])
