"""tracker-check on a reference tracker: its stability and the relative pose's noise (issue 20)."""
import json

import numpy as np
from scipy.spatial.transform import Rotation

from scanmap import geometry
from scanmap.cli import main
from scanmap.config import ReferenceConfig, TrackerCheckConfig
from scanmap.session import PoseStream, write_poses_csv

from pipelines.tracker_check import check_reference, format_reference_summary


def _pair(bias_mm=25.0, push_mm=0.0, seed=0, jitter_mm=0.3):
    """A camera tracker and a reference, both at rest 3 m apart, for 30 s at 250 Hz, with a loss at 15 s
    after which both see the same change of frame."""
    rng = np.random.default_rng(seed)
    t = np.arange(0, 30, 1 / 250)
    B = np.eye(4)
    B[:3, 3] = np.array([1.0, -0.5, 0.3]) / np.linalg.norm([1.0, -0.5, 0.3]) * bias_mm / 1000
    B[:3, :3] = Rotation.from_rotvec([0, 0, np.deg2rad(0.5)]).as_matrix()
    after = (t >= 16.0)[:, None, None]
    Bt = np.where(after, B, np.eye(4))
    cam = Bt @ np.tile(geometry.make_T(np.eye(3), [1.0, 0.5, 1.2]), (len(t), 1, 1))
    ref = Bt @ np.tile(geometry.make_T(np.eye(3), [-2.0, 1.5, 1.5]), (len(t), 1, 1))
    if push_mm:
        ref[:, 1, 3] += np.clip((t - 20) / 2, 0, 1) * push_mm / 1000
    for T in (cam, ref):
        T[:, :3, 3] += rng.normal(0, jitter_mm / 1000, (len(t), 3))
    valid = ~((t >= 15.0) & (t < 16.0))
    return PoseStream(t, cam, valid), PoseStream(t, ref, np.ones(len(t), bool))


def test_relative_spread_cancels_the_resolve():
    cam, ref = _pair()
    res = check_reference(ref, cam, TrackerCheckConfig(), ReferenceConfig(), "static")
    assert res["usable"], res["reason"]
    rel = res["relative"]
    assert rel["camera_spread_mm"] > 8 and rel["relative_spread_mm"] < 1.0
    assert abs(rel["relative_noise_mm"] - rel["camera_noise_mm"]) < 0.2
    assert res["analysis"]["frame_changes"] == 1
    assert "usable as a reference" in format_reference_summary(res)


def test_moving_reference_reported():
    cam, ref = _pair(push_mm=4.0)
    res = check_reference(ref, cam, TrackerCheckConfig(), ReferenceConfig(), "static")
    assert not res["usable"] and "moved" in res["reason"]
    assert "relative_spread_mm" not in res["relative"]
    assert "NOT usable" in format_reference_summary(res)


def test_cli_reads_the_sessions_reference(tmp_path, capsys):
    cam, ref = _pair()
    d = tmp_path / "session"
    d.mkdir()
    write_poses_csv(d / "poses.csv", cam)
    write_poses_csv(d / "poses_reference.csv", ref)
    main(["tracker-check", str(d), "-o", str(tmp_path / "out"), "--no-plots"])
    data = json.loads((tmp_path / "out" / "tracker_check.json").read_text())
    assert data["reference"]["usable"] and data["reference"]["relative"]["relative_spread_mm"] < 1.0
    assert "reference tracker:" in capsys.readouterr().err
    assert main(["tracker-check", str(d / "poses.csv"), "-o", str(tmp_path / "o2"), "--no-plots",
                 "--reference", str(tmp_path / "nope.csv")]) != 0
