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
    """index-yank's Index HMD: its gyro reads 4x (500 deg/s range), and saturates in the yanks."""
    from devices.lighthouse.offline import solve_file
    res = solve_file(LH / "index-yank-up-down.rec.gz")
    d = res.devices[0]
    assert d.smoothed is not None and d.smoothed.gyro_factor == 0.25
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

