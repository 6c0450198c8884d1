"""Lighthouse solving in bounded time on the shared recordings: analytic Jacobians, wrong stations and bad
input, figures of merit, agreement with the reference, IMU-rate poses."""
from __future__ import annotations

import gzip
import shutil

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from devices.lighthouse import lh1, lh2
from devices.lighthouse.basestation import load_basestations
from devices.lighthouse.merit import covered_share, figure_of_merit, find_jumps, MeritConfig
from devices.lighthouse.model import object_from_config
from devices.lighthouse.offline import solve_file
from devices.lighthouse.rec import read_rec
from devices.lighthouse.replay import (compare_to_reference, measurements_from_recording, reference_residuals,
                                       stations_for_recording)
from devices.lighthouse.solver import (ABOVE_RMS, GAVE_UP, OVER_BUDGET, CycleProblem, CycleSolver, SolverConfig,
                                       solve_measurements)

CAL2 = np.array([[0.0, -0.047, 0.15, 2.37, -0.0044, 0.48, -0.18], [-0.0074, 0.046, 0.33, 2.71, -0.0036, 0.97, -0.22]])
CAL1 = np.zeros((2, 7))
CAL1[:, :5] = [[0.058, 0.0013, -0.0019, 2.89, 0.0047], [0.062, 0.0001, -0.0036, 0.024, -0.004]]


@pytest.mark.parametrize("model,cal", [(lh2, CAL2), (lh1, CAL1)])
def test_analytic_gradient_matches_finite_differences(model, cal):
    rng = np.random.default_rng(3)
    p = rng.normal(size=(300, 3)) * [0.8, 0.8, 0.5] + [0, 0, -2.5]
    ax = rng.integers(0, 2, len(p))
    a, g = model.reproject_axis_grad(p, cal[ax], ax)
    assert np.allclose(a, model.reproject_axis(p, cal[ax], ax), atol=1e-12)
    h = 1e-6
    num = np.stack([(model.reproject_axis(p + h * e, cal[ax], ax) - model.reproject_axis(p - h * e, cal[ax], ax))
                    / (2 * h) for e in np.eye(3)], 1)
    assert np.abs(g - num).max() < 1e-7 * max(1.0, np.abs(num).max())


@pytest.fixture(scope="module")
def haagh(lh):
    rec = read_rec(lh / "haagh-tracking.rec.gz")
    stations, _ = stations_for_recording(rec, load_basestations(lh / "haagh-tracking.rec.gz.json"))
    return rec, stations


def _slice(rec, dev, stations, t0, t1):
    meas = measurements_from_recording(rec, dev, stations)
    m = (meas[0] >= meas[0][0] + t0) & (meas[0] < meas[0][0] + t1)
    return tuple(a[m] for a in meas)


def test_pose_jacobian_matches_finite_differences(haagh):
    rec, stations = haagh
    obj = object_from_config("T20", rec.devices["T20"].config)
    t, lh_i, s, ax, a = _slice(rec, "T20", stations, 3.0, 3.02)
    prob = CycleProblem(obj, stations, lh_i, s, ax, a)
    R = Rotation.from_rotvec([0.3, -0.2, 1.0]).as_matrix()
    tv = np.array([0.1, 0.2, 0.3])
    r, J = prob.residual_jac(R[None], tv[None])
    h = 1e-7
    for j in range(6):
        d = np.zeros(6)
        d[j] = h
        rj, _ = prob.residual_jac((Rotation.from_rotvec(d[:3]).as_matrix() @ R)[None], (tv + d[3:])[None], jac=False)
        assert np.allclose((rj[0] - r[0]) / h, J[0, :, j], atol=1e-4)


@pytest.mark.parametrize("dev", ["T20", "KN0"])
def test_haagh_devices_agree_with_external_pose(haagh, dev):
    rec, stations = haagh
    obj = object_from_config(dev, rec.devices[dev].config)
    sol = solve_measurements(obj, stations, *_slice(rec, dev, stations, 2.0, 6.0))
    t_ref, T_ref = rec.devices[dev].poses("EXTERNAL_POSE")
    c = compare_to_reference(sol, t_ref, T_ref, settle_s=0.5)
    assert c.n > 150
    assert c.median_mm <= 2.0 and c.p95_mm <= 10.0
    assert covered_share(sol.t[sol.valid], (sol.t[0], sol.t[-1]), 0.05) > 0.95


def test_where_kn1_disagrees_the_reference_contradicts_the_light(haagh):
    """KN1 is swung fast: where libsurvive's reference is centimetres off our poses, the sweep angles
    under the reference's poses miss by far more than under ours, i.e. the reference is off there; and
    not only by a lag of its time stamps: shifted by -10..+20 ms it misses them as much."""
    rec, stations = haagh
    obj = object_from_config("KN1", rec.devices["KN1"].config)
    meas = _slice(rec, "KN1", stations, 2.0, 6.0)
    sol = solve_measurements(obj, stations, *meas)
    t_ref, T_ref = rec.devices["KN1"].poses("EXTERNAL_POSE")
    from scanmap.geometry import interpolate_poses, pose_error
    _, last = np.unique(t_ref[::-1], return_index=True)
    k = np.sort(len(t_ref) - 1 - last)
    t_ref, T_ref = t_ref[k], T_ref[k]
    v = sol.valid & (sol.t > t_ref[0]) & (sol.t < t_ref[-1])
    dist, _ = pose_error(interpolate_poses(t_ref, T_ref, sol.t[v]), sol.T_world_obj[v])
    tc, ref_rms = reference_residuals(obj, stations, meas, t_ref, T_ref, 0.02)
    j = np.clip(np.searchsorted(tc, sol.t[v]), 0, len(tc) - 1)
    far = dist > 0.03
    assert far.sum() >= 5 and np.median(sol.rms_rad[v][far]) < 2e-3
    assert np.nanmedian(ref_rms[j][far]) > 4 * np.median(sol.rms_rad[v][far])
    assert np.median(dist[~far]) < 0.01
    for shift in (-0.01, 0.01, 0.02):
        tc, rr = reference_residuals(obj, stations, meas, t_ref + shift, T_ref, 0.02)
        assert np.nanmedian(rr[np.clip(np.searchsorted(tc, sol.t[v]), 0, len(tc) - 1)][far]) \
            > 4 * np.median(sol.rms_rad[v][far])


def test_wrong_station_poses_end_quickly_and_are_counted(haagh):
    """A calibration whose station poses are wrong: no valid pose, every cycle counted, work bounded."""
    rec, stations = haagh
    bad = []
    for b in stations:
        nb = type(b)(b.index, b.channel, b.id, b.T_world_lh.copy(), b.cal, b.gen)
        nb.T_world_lh[:3, :3] = Rotation.from_euler("z", 70, degrees=True).as_matrix() @ nb.T_world_lh[:3, :3]
        nb.T_world_lh[:3, 3] += [0.8, -0.5, 0.3]
        bad.append(nb)
    obj = object_from_config("T20", rec.devices["T20"].config)
    meas = _slice(rec, "T20", bad, 2.0, 5.0)
    cfg = SolverConfig()
    cs = CycleSolver(obj, bad, cfg)
    sol = solve_measurements(obj, bad, *meas, cfg, solver=cs)
    assert len(sol) > 100 and sol.valid.mean() < 0.2
    counts = sol.status_counts()
    assert sum(counts.get(k, 0) for k in ("given up (no fit)", "skipped (time budget)", "residual above limit")) \
        >= 0.8 * len(sol)
    assert np.isin(sol.status, [GAVE_UP, OVER_BUDGET, ABOVE_RMS]).sum() >= 0.8 * len(sol)
    # the budget: seeded starts stop once the solver used its share of the data time (+ one cycle's cap)
    dur = meas[0][-1] - meas[0][0]
    assert cs.spent_s <= cfg.budget_allowance_s + cfg.budget_ratio * dur + 2 * cfg.cycle_budget_s + 1.0
    fm = figure_of_merit("T20", sol, bad, (meas[0][0], meas[0][-1]), [0, 1])
    assert fm.verdict == "NOT usable"


def test_moved_station_is_dropped_and_taken_back(lh):
    """tracker-lh-move: station ch0 stands elsewhere than its calibration pose until it is moved into place."""
    from devices.lighthouse.pcap import replay_pcap
    from devices.lighthouse.replay import measurements_from_stream
    cap = replay_pcap(lh / "tracker-lh-move.pcap.gz")
    stations = load_basestations(lh / "tracker-lh-move.pcap.gz.json")
    (d,) = [d for d in cap.devices.values() if d.config is not None]
    obj = object_from_config(d.name, d.config)
    meas = measurements_from_stream(d, stations, obj)
    m = (meas[0] >= meas[0].min() + 9.0) & (meas[0] < meas[0].min() + 16.0)
    # (not relocalised: test_lighthouse_relocate.py has the station's pose solved again)
    sol = solve_measurements(obj, stations, *(a[m] for a in meas), SolverConfig(relocate_cycles=0))
    ch0 = [i for i, b in enumerate(stations) if b.channel == 0][0]
    kinds = [(k, kind) for _, k, kind, _ in sol.station_events]
    assert kinds == [(ch0, "dropped"), (ch0, "readmitted")]
    assert sol.station_events[0][3] > 0.05                # off the others' pose by more than 50 mrad
    assert sol.valid.mean() > 0.95 and np.nanmedian(sol.rms_rad) < 1.5e-3
    fm = figure_of_merit(d.name, sol, stations, (meas[0][m][0], meas[0][m][-1]), [0, 1, 2, 3])
    assert "dropped base station ch0" in " ".join(fm.station_events) and fm.verdict == "usable with care"


def _corrupt_gzip(src, dst, keep=0.5, flip=False):
    raw = gzip.decompress(src.read_bytes()) if not flip else src.read_bytes()
    if flip:
        b = bytearray(raw)
        rng = np.random.default_rng(0)
        for i in rng.integers(len(b) // 3, len(b), 40):
            b[i] ^= 0xFF
        dst.write_bytes(bytes(b))
    else:
        dst.write_bytes(gzip.compress(raw[: int(len(raw) * keep)])[:-8])     # cut, no gzip trailer


@pytest.mark.parametrize("damage", ["truncated", "corrupted"])
def test_damaged_capture_gives_warnings_and_a_partial_result(lh, tmp_path, damage):
    src = lh / "tracker-lh-move.pcap.gz"
    dst = tmp_path / "cap.pcap.gz"
    _corrupt_gzip(src, dst, flip=damage == "corrupted")
    shutil.copy(str(src) + ".json", str(dst) + ".json")
    shutil.copy(str(src) + ".usbdevs", str(dst) + ".usbdevs")
    res = solve_file(f"pcap://{dst}")
    assert res.warnings
    (d,) = res.devices
    assert d.sol.valid.sum() > 50
    assert res.duration_s < 22.0


def _damaged_rec(src, dst, damage: str) -> None:
    raw = src.read_bytes()
    rng = np.random.default_rng(3)
    if damage == "truncated":
        dst.write_bytes(raw[: int(len(raw) * 0.4)])
    elif damage == "corrupted":
        b = bytearray(raw)
        for i in rng.integers(len(b) // 2, len(b), 20):
            b[i] ^= 0xFF
        dst.write_bytes(bytes(b))
    else:                                      # a fifth of the lines with their fields in another order
        lines = gzip.open(src, "rt").read(2_000_000).splitlines(keepends=True)[:-1]
        for i in rng.choice(len(lines), len(lines) // 5, replace=False):
            if " CONFIG " not in lines[i]:
                p = lines[i].split()
                rng.shuffle(p)
                lines[i] = " ".join(p) + "\n"
        dst.write_bytes(gzip.compress("".join(lines).encode()))


@pytest.mark.parametrize("damage", ["truncated", "corrupted", "garbled"])
def test_damaged_recording_gives_warnings_and_a_partial_result(lh, tmp_path, damage):
    """A cut, a byte-corrupted and a garbled (shuffled fields) recording: warnings, poses for what is left,
    and neither the duration nor the figure of merit blown up by garbage times."""
    src = lh / "lh2_test_cal.rec.gz"
    dst = tmp_path / "rec.rec.gz"
    _damaged_rec(src, dst, damage)
    shutil.copy(str(src) + ".json", str(dst) + ".json")
    res = solve_file(dst)
    assert res.warnings
    (d,) = res.devices
    assert 2.0 < res.duration_s < 17.0
    fm = figure_of_merit(d.name, d.sol, res.stations, d.t_span, d.stations_seen)
    assert d.sol.valid.sum() > 50 and fm.valid_share > 0.8, (fm.valid_share, fm.verdict)
    if damage == "garbled":
        assert any("malformed line(s) skipped" in w for w in res.warnings)


def test_out_of_sequence_times_are_dropped_and_pauses_kept():
    from devices.lighthouse.rec import in_sequence
    t = np.r_[np.arange(0, 1, 0.01), np.arange(5, 6, 0.01)]           # a 4 s pause of the recorder
    bad = t.copy()
    bad[[0, 30, 31, 150]] = [3e9, -7.0, 2e5, 17.0]                     # swapped fields, two of them adjacent
    assert in_sequence(t).all()
    assert np.flatnonzero(~in_sequence(bad)).tolist() == [0, 30, 31, 150]


def test_wrong_calibration_file_is_one_line(lh, tmp_path):
    """The calibration of another setup: its channels are not the recording's, so there is nothing to solve."""
    res = solve_file(lh / "haagh-tracking.rec.gz", calibration=lh / "lh2_test_cal.rec.gz.json", devices=["T20"])
    assert not res.devices
    assert any("wrong calibration file?" in w and "the device saw ch2, ch8" in w for w in res.warnings)


def test_imu_rate_poses_follow_the_reference(haagh):
    from devices.lighthouse.imu import device_to_host_time, gyro_in_pose_frame, imu_rate_poses
    from devices.lighthouse.solver import PoseSolution
    rec, stations = haagh
    d = rec.devices["KN0"]
    obj = object_from_config("KN0", d.config)
    meas = _slice(rec, "KN0", stations, 2.0, 6.0)
    sol = solve_measurements(obj, stations, *meas)
    imu = d.table("i")
    t_imu = device_to_host_time(imu["timecode"], imu["t"])
    w = gyro_in_pose_frame(d.config, np.stack([imu["gx"], imu["gy"], imu["gz"]], 1))
    sel = (t_imu > sol.t[0]) & (t_imu < sol.t[-1])
    t, T, ok = imu_rate_poses(sol, t_imu[sel], w[sel])
    span = sol.t[-1] - sol.t[0]
    assert ok.sum() / span > 3 * sol.valid.sum() / span          # several poses per optical fix
    t_ref, T_ref = d.poses("EXTERNAL_POSE")
    z = np.zeros(len(t))
    c_imu = compare_to_reference(PoseSolution(t, T, ok, z, z, z, z, z), t_ref, T_ref, settle_s=0.5)
    c_opt = compare_to_reference(sol, t_ref, T_ref, settle_s=0.5)
    assert c_imu.n > 3 * c_opt.n
    assert c_imu.median_mm <= 2.0 and c_imu.p95_mm <= 1.5 * c_opt.p95_mm + 1.0


def test_jumps_and_coverage():
    t = np.arange(500) * 0.02
    p = np.stack([np.sin(t), 0.3 * t, np.zeros_like(t)], 1)
    p[200:, 2] += 0.012                                   # a 12 mm step that stays
    p[300, 1] += 0.02                                     # a 20 mm spike
    j = find_jumps(t, p, MeritConfig())
    assert [round(x["t"], 2) for x in j] == [4.0, 6.0] and 11 < j[0]["size_mm"] < 13
    assert covered_share(np.array([1.0, 1.02, 1.04]), (0.0, 10.0), 0.05) == pytest.approx(0.014)
    assert covered_share(np.arange(0, 10, 0.02), (0.0, 10.0), 0.05) == pytest.approx(1.0)
