import json

import numpy as np
import pytest

from devices.simulator.scan import simulate
from devices.simulator.truth import load_truth, read_labelled_ply
from scanmap.trajectory import read_tum
from scanmap import geometry
from scanmap.camera import depth_to_points
from scanmap.cli import main
from scanmap.config import SimulatorConfig
from scanmap.session import open_session, read_poses_csv

pytest.importorskip("open3d")


@pytest.fixture(scope="module")
def scan_all(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "all"
    simulate(out, SimulatorConfig(seed=3, frames=10, faults="all"))
    return out


@pytest.fixture(scope="module")
def scan_none(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "none"
    rc = main(["simulate", str(out), "--seed", "5", "--frames", "8", "--faults", "none", "--quiet"])
    assert rc == 0
    return out


def test_session_and_truth_files(scan_all):
    s = open_session(scan_all / "session")
    assert len(s.frames) == 10 and not s.warnings
    assert s.camera.width == 352 and s.camera.depth == "radial"
    f = s.load_frame(0)
    assert f.amplitude is not None and f.confidence is not None and 0.3 < f.valid.mean() < 1
    # faults "all" draws the tracker's rate (30-1000 Hz), stamp jitter and dropped samples per seed
    dt = np.diff(s.poses.t)
    rate = s.devices["tracker"]["rate_hz"]
    assert np.all(dt > 0) and 30 <= rate <= 1000
    assert abs(np.median(dt) - 1 / rate) < 0.25 / rate
    assert s.poses.t[0] < s.frames[0].t and s.poses.t[-1] > s.frames[-1].t
    truth = load_truth(scan_all / "truth")
    assert truth.session_path == (scan_all / "session").resolve()
    assert len(truth.t) == 10 and np.allclose(truth.t, [fr.t for fr in s.frames])
    # a non-trivial hand-eye transform, stored as is (no perturbation asked)
    T_tc = np.asarray(truth.meta["T_tracker_camera"])
    assert np.allclose(s.T_tracker_camera, T_tc)
    assert 0.03 <= np.linalg.norm(T_tc[:3, 3]) <= 0.06
    for name in ("scene.ply", "obstacles.json", "faults.json", "tracker_poses.csv", "surface_samples.ply"):
        assert (scan_all / "truth" / name).stat().st_size > 0
    faults = json.loads((scan_all / "truth" / "faults.json").read_text())
    assert faults["mode"] == "all" and 0.1 <= faults["jitter_mm"] <= 0.8
    obs = json.loads((scan_all / "truth" / "obstacles.json").read_text())
    assert obs["floor"]["normal"] == [0.0, 0.0, 1.0]
    assert sum(o["kind"] == "wall" for o in obs["obstacles"]) == 4
    assert obs["planning_scene"]["format"] == "scanmap-obstacles"


def test_true_tracker_stream_is_the_camera_path(scan_all):
    truth = load_truth(scan_all / "truth")
    stream = read_poses_csv(scan_all / "truth" / "tracker_poses.csv")
    T_tc = np.asarray(truth.meta["T_tracker_camera"])
    T_cam = geometry.interpolate_poses(stream.t, stream.T_tracking_tracker, truth.t) @ T_tc
    d, a = geometry.pose_error(truth.T_world_camera, T_cam)
    assert d.max() < 1e-3 and np.degrees(a).max() < 0.05


def test_surface_samples_lie_on_the_mesh_and_are_labelled(scan_all):
    import open3d as o3d

    pts, lab = read_labelled_ply(scan_all / "truth" / "surface_samples.ply")
    assert len(pts) > 10000
    mesh = o3d.t.io.read_triangle_mesh(str(scan_all / "truth" / "scene.ply"))
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(mesh)
    d = rc.compute_distance(o3d.core.Tensor(pts[::20].astype(np.float32))).numpy()
    assert np.percentile(d, 99) < 1e-4
    assert (lab == 0).any() and (lab > 0).any()
    assert np.allclose(pts[lab == 0, 2], 0, atol=1e-5)            # the floor is the plane z = 0
    # ~5 mm voxels: no two samples closer than a voxel diagonal apart in the same voxel
    key = np.floor(pts / 0.005).astype(np.int64)
    assert len(np.unique(key, axis=0)) == len(pts)


def test_depth_at_true_poses_matches_the_scene(scan_none):
    import open3d as o3d

    s = open_session(scan_none / "session")
    truth = load_truth(scan_none / "truth")
    mesh = o3d.t.io.read_triangle_mesh(str(truth.mesh_path))
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(mesh)
    f = s.load_frame(4)
    p, _ = depth_to_points(f.depth_m, s.camera, f.valid)
    d = rc.compute_distance(o3d.core.Tensor(geometry.transform_points(truth.T_world_camera[4], p).astype(np.float32))).numpy()
    assert np.median(d) < 0.012
    # without faults, the tracker prior @ T_tracker_camera is the true camera pose up to jitter
    t, T, valid = s.camera_poses_prior()
    assert valid.all()
    dist, ang = geometry.pose_error(truth.T_world_camera, T)
    assert dist.max() < 4e-3 and np.degrees(ang).max() < 0.2


def test_same_seed_same_scan(scan_none, tmp_path):
    out = tmp_path / "again"
    simulate(out, SimulatorConfig(seed=5, frames=8, faults="none"))
    a, b = open_session(scan_none / "session"), open_session(out / "session")
    assert np.array_equal(a.load_frame(7).depth_m, b.load_frame(7).depth_m)
    assert np.array_equal(a.poses.T_tracking_tracker, b.poses.T_tracking_tracker)


def test_hand_eye_error_static_and_latency(tmp_path):
    out = tmp_path / "he"
    rc = main(["simulate", str(out), "--seed", "2", "--frames", "3", "--faults", "none", "--quiet", "--static",
               "--hand-eye-error-mm", "5", "--hand-eye-error-deg", "1", "--latency-ms", "20"])
    assert rc == 0
    s = open_session(out / "session")
    truth = load_truth(out / "truth")
    T_true = np.asarray(truth.meta["T_tracker_camera"])
    d, a = geometry.pose_error(T_true, s.T_tracker_camera)
    assert d == pytest.approx(0.005, abs=1e-6) and np.degrees(a) == pytest.approx(1.0, abs=1e-6)
    t, T = read_tum(out / "truth" / "camera_poses.txt")
    assert np.allclose(T, T[0])                                  # static
    assert np.allclose(t, 1.02 + np.arange(3) * 0.2)              # stored t = exposure + latency


def test_refuses_an_existing_scan_and_bad_options(scan_none, capsys):
    assert main(["simulate", str(scan_none), "--frames", "2", "--quiet"]) == 2
    assert "already holds" in capsys.readouterr().err
    assert main(["simulate", str(scan_none / "x"), "--frames", "0", "--quiet"]) == 2
    assert "frames" in capsys.readouterr().err
    assert main(["simulate", str(scan_none / "y"), "--obstacles", "9", "--quiet"]) == 2
    assert "4..8" in capsys.readouterr().err


def test_rig_drives_a_live_tracker_like_the_recording(tmp_path):
    """A live wrapper (devices helper) feeding the rig's true stream chunk by chunk gets the recorded samples.
    Host-side stamp jitter and dropped samples are the recorder's view, not the tracker's: drawn off here."""
    from devices.simulator.scan import make_rig

    cfg = SimulatorConfig(seed=3, frames=10, faults="all", draw_timing=False)
    simulate(tmp_path / "all", cfg)
    rig = make_rig(cfg)
    s = open_session(tmp_path / "all" / "session")
    t = rig.t_tracker
    chunks = [rig.tracker.apply(t[i:i + 50], rig.true_tracker(t[i:i + 50])) for i in range(0, len(t), 50)]
    T = np.concatenate([c[0] for c in chunks])
    valid = np.concatenate([c[1] for c in chunks])
    assert np.array_equal(valid, s.poses.valid)
    assert np.abs(T[:, :3, 3] - s.poses.T_tracking_tracker[:, :3, 3]).max() < 2e-6    # CSV rounding
    fr = rig.render(2)
    from devices.simulator.tof import depth_to_raw

    stored = np.round(s.load_frame(2).depth_m.astype(np.float64) * 1000).astype(np.uint16)
    assert np.array_equal(depth_to_raw(fr.depth_m, s.camera), stored)


def test_config_file_gives_defaults_and_options_override(tmp_path, capsys):
    cfg = tmp_path / "sim.toml"
    cfg.write_text('[simulator]\nseed = 4\nframes = 2\nfaults = "none"\njitter_mm = 0.3\n')
    assert main(["simulate", str(tmp_path / "a"), "--config", str(cfg), "--frames", "3", "--quiet"]) == 0
    truth = load_truth(tmp_path / "a" / "truth")
    assert truth.meta["seed"] == 4 and len(truth.t) == 3 and truth.meta["settings"]["jitter_mm"] == 0.3
    cfg.write_text("[simulator]\nframez = 2\n")
    assert main(["simulate", str(tmp_path / "b"), "--config", str(cfg), "--quiet"]) == 2
    assert "frames" in capsys.readouterr().err


def _rotation_axes(T, lag):
    from scanmap import geometry

    R_rel = np.swapaxes(T[:-lag, :3, :3], 1, 2) @ T[lag:, :3, :3]
    w = geometry.log_se3(geometry.make_T(R_rel, np.zeros((len(R_rel), 3))))[:, 3:]
    big = np.linalg.norm(w, axis=1) > np.radians(2)
    return w[big] / np.linalg.norm(w[big], axis=1, keepdims=True)


def test_calibration_motion_turns_about_three_axes(tmp_path):
    """`--motion calibration` waves the camera so that AX = XB sees rotation about every axis; the
    hand-held walk turns mostly about the vertical."""
    from devices.simulator.path import CalibrationPath, make_path
    from scanmap.cli import main

    t = np.arange(0, 12, 0.2)
    sv_cal = np.linalg.svd(_rotation_axes(CalibrationPath().poses(t), 3), compute_uv=False)
    sv_walk = np.linalg.svd(_rotation_axes(make_path(1, 1.5, (4.0, 4.0), 0.0, 12.0).poses(t), 3), compute_uv=False)
    assert sv_cal[2] / sv_cal[0] > 0.2, sv_cal
    assert sv_walk[2] / sv_walk[0] < sv_cal[2] / sv_cal[0], (sv_walk, sv_cal)
    out = tmp_path / "cal"
    assert main(["simulate", str(out), "--seed", "1", "--frames", "3", "--faults", "none",
                 "--motion", "calibration", "--quiet"]) == 0
    _, T = read_tum(out / "truth" / "camera_poses.txt")
    assert len(T) == 3 and np.all(np.isfinite(T))
