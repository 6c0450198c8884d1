"""Gyro-fused smoothing of light poses (devices/lighthouse/smooth.py): synthetic chains and real recordings."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from devices.lighthouse.smooth import SmoothConfig, _links, gyro_between, smooth_poses
from devices.lighthouse.solver import PoseSolution

LH = Path(__file__).resolve().parents[2] / "shared" / "data" / "lighthouse"
if not LH.exists():
    LH = Path("/work/shared/data/lighthouse")


def _truth(n_imu=3000, hz=500.0):
    """A body turning about a wandering axis: IMU times (n,), body rates (n,3), R(t) at the samples."""
    t = np.arange(n_imu) / hz
    w = np.stack([1.5 * np.sin(1.3 * t), 0.8 * np.cos(0.7 * t), 1.0 + 0.5 * np.sin(2.1 * t)], 1)
    rv = np.vstack([np.zeros(3), w[1:] * np.diff(t)[:, None]])
    R = [Rotation.identity()]
    for v in rv[1:]:
        R.append(R[-1] * Rotation.from_rotvec(v))
    return t, w, Rotation.concatenate(R)


def _light(t, R, sigma_deg, every=10, seed=7):
    """Light poses at every `every`-th sample with `sigma_deg` orientation noise, as a PoseSolution."""
    rng = np.random.default_rng(seed)
    idx = np.arange(5, len(t) - 5, every)
    k = len(idx)
    noise = Rotation.from_rotvec(rng.normal(0, np.radians(sigma_deg), (k, 3)))
    T = np.tile(np.eye(4), (k, 1, 1))
    T[:, :3, :3] = (noise * R[idx]).as_matrix()
    T[:, :3, 3] = rng.normal(0, 0.01, (k, 3))
    rms = np.full(k, 1e-3)
    m = np.full(k, 40)
    s2 = 1e-6 * 40 / 34
    jtj = np.zeros((k, 6, 6))
    jtj[:, [0, 1, 2], [0, 1, 2]] = s2 / np.radians(sigma_deg) ** 2
    jtj[:, [3, 4, 5], [3, 4, 5]] = s2 / 1e-6
    z = np.zeros(k, int)
    sol = PoseSolution(t[idx], T, np.ones(k, bool), rms, z + 20, m, z + 2, z, jtj=jtj)
    return sol, idx


def _angle_deg(Ta, Rb):
    return np.degrees(np.linalg.norm((Rotation.from_matrix(Ta[:, :3, :3]) * Rb.inv()).as_rotvec(), axis=1))


def test_gyro_between_composes_to_the_true_rotation():
    t, w, R = _truth()
    q = t[[100, 400, 1700]] + 0.0007            # between samples
    dR = gyro_between(t, w, q)
    # the truth at a query 0.7 ms past sample j: 0.7 ms into the next interval, at its rate
    Rq = [R[j] * Rotation.from_rotvec(w[j + 1] * 0.0007) for j in (100, 400, 1700)]
    true = [Rq[0].inv() * Rq[1], Rq[1].inv() * Rq[2]]
    for a, b in zip(dR, true):
        assert np.degrees(np.linalg.norm((a.inv() * b).as_rotvec())) < 1e-6


def test_smoothing_averages_light_noise_and_finds_the_bias():
    t, w, R = _truth()
    sol, idx = _light(t, R, sigma_deg=1.0)
    bias = np.array([0.02, -0.01, 0.015])
    sm = smooth_poses(sol, t, w + bias)          # the gyro reads a constant bias too
    raw = np.median(_angle_deg(sol.T_world_obj, R[idx]))
    fused = np.median(_angle_deg(sm.T_world_obj, R[idx]))
    assert sm.used.all() and sm.gyro_factor == 1.0
    assert fused < 0.35 * raw, (raw, fused)
    assert np.allclose(sm.bias, bias, atol=3e-3), sm.bias
    # no correlation in J^T J: the positions stay where the light put them
    assert np.allclose(sm.T_world_obj[:, :3, 3], sol.T_world_obj[:, :3, 3])


def test_windows_give_the_one_chain_result_and_each_its_own_bias():
    """A long recording is fused in overlapping windows (memory), each with its own bias, which the corrected
    gyro applies: as close to the truth as the one chain over the whole (windows of 6 s here, where a window's
    bias is less well found than over 24 s: 0.02 deg median apart; 120 s on a recording, where they agree to
    0.001-0.007 deg); the gyro links formed in blocks match the whole stream's."""
    t, w, R = _truth(n_imu=12000)               # 24 s at 500 Hz
    sol, idx = _light(t, R, sigma_deg=1.0)
    bias = np.array([0.02, -0.01, 0.015])
    whole = smooth_poses(sol, t, w + bias, SmoothConfig(window_s=1e9))
    cfg = SmoothConfig(window_s=6.0, margin_s=3.0)
    win = smooth_poses(sol, t, w + bias, cfg)
    assert len(win.biases) == 4 and whole.biases.shape == (1, 3) and np.allclose(win.biases, bias, atol=5e-3)
    diff = _angle_deg(win.T_world_obj, Rotation.from_matrix(whole.T_world_obj[:, :3, :3]))
    assert win.used.all() and np.median(diff) < 0.04 and diff.max() < 0.15, (np.median(diff), diff.max())
    err_win, err_whole = np.median(_angle_deg(win.T_world_obj, R[idx])), np.median(_angle_deg(whole.T_world_obj, R[idx]))
    assert err_win < 1.05 * err_whole, (err_win, err_whole)
    assert abs(win.consistency - whole.consistency) < 0.05 and abs(win.gyro_consistency - whole.gyro_consistency) < 0.05
    # the gyro as the fused poses see it: each sample with its window's bias
    k = np.searchsorted(win.bias_edges, t, side="right") - 1
    assert np.allclose(win.corrected_gyro(t, w + bias), w + bias - win.biases[np.clip(k, 0, 3)])
    from devices.lighthouse.smooth import _gyro_links
    a, b = _gyro_links(t, w, sol.t, block=7), gyro_between(t, w, sol.t)
    assert np.degrees(np.linalg.norm((a.inv() * b).as_rotvec(), axis=1)).max() < 1e-9


def test_a_gyro_on_another_range_is_rescaled_and_saturated_samples_cut_the_chain():
    t, w, R = _truth()
    sol, idx = _light(t, R, sigma_deg=0.5)
    sm = smooth_poses(sol, t, 4.0 * w)           # a 500 deg/s part read as 2000 deg/s
    assert sm.gyro_factor == 0.25
    assert np.median(_angle_deg(sm.T_world_obj, R[idx])) < np.median(_angle_deg(sol.T_world_obj, R[idx]))
    sat = np.zeros(len(t), bool)
    sat[[1000, 1001, 2000]] = True
    link = _links(sol.t, t, sat, SmoothConfig())
    cut = np.flatnonzero(~link)
    assert len(cut) == 2 and all(sol.t[c] < t[s] <= sol.t[c + 1] + 0.002 for c, s in zip(cut, (1000, 2000)))


def test_a_cycle_the_gyro_contradicts_is_not_followed():
    t, w, R = _truth()
    sol, idx = _light(t, R, sigma_deg=0.3)
    bad = len(idx) // 2
    flip = Rotation.from_rotvec([0, 0, np.radians(20)])
    sol.T_world_obj[bad, :3, :3] = (flip * Rotation.from_matrix(sol.T_world_obj[bad, :3, :3])).as_matrix()
    sm = smooth_poses(sol, t, w)
    err = _angle_deg(sm.T_world_obj, R[idx])
    assert err[bad] < 2.0 and np.median(np.delete(err, bad)) < 0.3


@pytest.mark.skipif(not (LH / "index-yank-up-down.rec.gz").exists(), reason="shared lighthouse data missing")
def test_index_yank_gyro_range_and_saturation_real():
    """index-yank's Index HMD: its gyro is on the 500 deg/s range (an HMD's, no IMU_SCALES line), which the
    light confirms (read at 2000 deg/s it turns 4x too fast), and saturates in the yanks."""
    from devices.lighthouse.offline import solve_file
    res = solve_file(LH / "index-yank-up-down.rec.gz")
    d = res.devices[0]
    assert d.smoothed is not None and d.smoothed.gyro_factor == 1.0
    light = replace(d.sol, T_world_obj=d.smoothed.T_light)
    assert smooth_poses(light, d.imu[0], 4 * d.imu[1], saturated=d.imu_saturated).gyro_factor == 0.25
    assert d.imu_saturated.sum() > 20
    # the fusion moves the light's orientations by about their own noise, not by the yanks' turns
    assert np.median(d.smoothed.moved_deg[d.smoothed.used]) < 2.0
    assert d.smoothed.used.mean() > 0.9


@pytest.mark.skipif(not (LH / "haagh-tracking.rec.gz").exists(), reason="shared lighthouse data missing")
def test_haagh_kn0_closer_to_the_reference_when_fused():
    from devices.lighthouse.replay import compare_to_reference
    from devices.lighthouse.offline import solve_file
    res = solve_file(LH / "haagh-tracking.rec.gz", devices=["KN0"])
    d = res.devices[0]
    kind, t_ref, T_ref = d.reference
    light = replace(d.sol, T_world_obj=d.smoothed.T_light)
    keep = d.sol.t >= t_ref[0]
    c_light = compare_to_reference(light.select(keep), t_ref, T_ref)
    c_fused = compare_to_reference(d.sol.select(keep), t_ref, T_ref)
    assert kind == "EXTERNAL_POSE"
    assert c_fused.median_mm < 0.8 * c_light.median_mm, (c_light, c_fused)
    assert c_fused.p95_mm < c_light.p95_mm, (c_light, c_fused)



def _gyro_mismatch_deg(T, t, imu, sm):
    """Median rotation (deg) between consecutive poses T (k,4,4) at t (k,) that the gyro does not explain."""
    dR = gyro_between(imu[0], imu[1] * sm.gyro_factor, t)
    R = Rotation.from_matrix(T[:, :3, :3])
    e = (R[:-1] * dR * Rotation.from_rotvec(-sm.bias[None] * np.diff(t)[:, None])).inv() * R[1:]
    return float(np.degrees(np.median(np.linalg.norm(e.as_rotvec()[np.diff(t) < 0.05], axis=1))))


@pytest.mark.skipif(not (LH / "haagh-tracking.rec.gz").exists(), reason="shared lighthouse data missing")
def test_fused_kn1_fits_light_and_gyro_better_than_its_reference():
    """haagh KN1 (swung fast): the fused poses fit the sweep angles almost as well as the light-only ones and
    follow the gyro; the reference (libsurvive's IMU filter) fits the light worse and the gyro less: the
    6 mm median between them is not ours to remove."""
    from devices.lighthouse.basestation import load_basestations
    from devices.lighthouse.model import object_from_config
    from devices.lighthouse.offline import _rec_imu
    from devices.lighthouse.rec import read_rec
    from devices.lighthouse.replay import measurements_from_recording, reference_residuals, stations_for_recording
    from devices.lighthouse.solver import solve_measurements
    from scanmap.geometry import interpolate_poses
    rec = read_rec(LH / "haagh-tracking.rec.gz")
    stations, _ = stations_for_recording(rec, load_basestations(LH / "haagh-tracking.rec.gz.json"))
    d = rec.devices["KN1"]
    obj = object_from_config("KN1", d.config)
    meas = measurements_from_recording(rec, "KN1", stations)
    m = (meas[0] >= meas[0][0] + 2.0) & (meas[0] < meas[0][0] + 7.0)
    meas = tuple(a[m] for a in meas)
    sol = solve_measurements(obj, stations, *meas)
    imu = _rec_imu(d, "head")
    sm = smooth_poses(sol, imu[0], imu[1], saturated=imu[2])
    u = sm.used
    rms = lambda t, T: float(np.nanmedian(reference_residuals(obj, stations, meas, t, T, 0.02)[1]))
    t_ref, T_ref = d.poses("EXTERNAL_POSE")
    _, last = np.unique(t_ref[::-1], return_index=True)
    k = np.sort(len(t_ref) - 1 - last)
    t_ref, T_ref = t_ref[k], T_ref[k]
    light, fused, ref = rms(sol.t[u], sm.T_light[u]), rms(sol.t[u], sm.T_world_obj[u]), rms(t_ref, T_ref)
    assert fused < 1.15 * light and ref > 1.3 * fused, (light, fused, ref)
    tu = sol.t[u][(sol.t[u] > t_ref[0]) & (sol.t[u] < t_ref[-1])]
    g_ref = _gyro_mismatch_deg(interpolate_poses(t_ref, T_ref, tu), tu, imu, sm)
    g_fused = _gyro_mismatch_deg(sm.T_world_obj[u], sol.t[u], imu, sm)
    g_light = _gyro_mismatch_deg(sm.T_light[u], sol.t[u], imu, sm)
    assert g_fused < 0.05 < g_ref < g_light, (g_fused, g_ref, g_light)


@pytest.mark.skipif(not (LH / "index-yank-up-down.rec.gz").exists(), reason="shared lighthouse data missing")
def test_index_yank_reference_misses_the_light():
    """index-yank's 20 mm from libsurvive's POSE: after the first yank that reference misses the sweep
    angles by ten times what our poses do (it stays 10-20 deg off, at rest too)."""
    from devices.lighthouse.basestation import load_basestations
    from devices.lighthouse.rec import read_rec
    from devices.lighthouse.replay import (measurements_from_recording, reference_residuals, solve_recording_device,
                                           stations_for_recording)
    f = LH / "index-yank-up-down.rec.gz"
    rec = read_rec(f)
    stations, _ = stations_for_recording(rec, load_basestations(str(f) + ".json"))
    obj, sol = solve_recording_device(rec, "T20", stations)
    t_ref, T_ref = rec.devices["T20"].poses("POSE")
    tc, rr = reference_residuals(obj, stations, measurements_from_recording(rec, "T20", stations), t_ref, T_ref, 0.02)
    late = tc > t_ref[0] + 2.0
    ours = np.nanmedian(sol.rms_rad[sol.valid & (sol.t > t_ref[0] + 2.0)])
    assert ours < 2e-3 and np.nanmedian(rr[late]) > 8 * ours, (ours, np.nanmedian(rr[late]))


def test_a_gyro_that_contradicts_the_light_is_not_applied():
    """A gyro in the wrong frame (axes swapped): the fusion would bend every cycle, so it is refused."""
    t, w, R = _truth()
    sol, idx = _light(t, R, sigma_deg=0.3)
    sm = smooth_poses(sol, t, w[:, [1, 2, 0]])
    assert sm.refused and sm.gyro_consistency > 10 and not sm.used.any()
    assert np.array_equal(sm.T_world_obj, sol.T_world_obj)
    ok = smooth_poses(sol, t, w)
    assert not ok.refused and ok.consistency < 2 and ok.gyro_consistency < 0.5
