"""The reference tracker through `scanmap reconstruct` (issue 20): poses relative to it at the entry of
the poses stage, the report's reference section, exports in --frame reference, bad input."""
import json
import logging

import numpy as np
import pytest

from scanmap.cli import main
from scanmap.config import Config
from scanmap.session import PoseStream, open_session
from scanmap.trajectory import read_tum

from devices.simulator.truth import load_truth
from pipelines.poses import prior_poses
from pipelines.reference import apply_reference

CFG = ("[registration]\nenabled = false\n[poses]\ntime_offset = 0.0\n[reconstruct]\nreport = false\nstitching = false\n"
       'exports = ["json"]\n[reference]\nenabled = {}\n')


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "sim"
    assert main(["simulate", str(out), "--seed", "8", "--frames", "12", "--reference", "--quiet"]) == 0
    return out


def test_simulated_session_and_truth_carry_the_reference(sim):
    s = open_session(sim / "session")
    assert s.reference_poses is not None and len(s.reference_poses) > 100
    assert s.meta["reference"]["serial"] == "sim-reference-8"
    truth = json.loads((sim / "truth" / "truth.json").read_text())
    ref = json.loads((sim / "truth" / truth["files"]["reference"]).read_text())
    assert np.asarray(ref["T_world_reference"]).shape == (4, 4) and ref["push"] is None
    assert (sim / "truth" / truth["files"]["reference_poses"]).read_text().startswith("t,tx")


def _reconstruct(sim, out, reference: bool, *extra) -> int:
    cfg = out.parent / f"cfg_{out.name}.toml"
    cfg.write_text(CFG.format(str(reference).lower()))
    return main(["reconstruct", str(sim / "session"), "-o", str(out), "--config", str(cfg), "--quiet", *extra])


def _after_loss_error_mm(t, T, truth) -> np.ndarray:
    loss = next(e for e in truth.faults if e["type"] == "loss")
    err = []
    for ti, Ti in zip(t, T):
        k = int(np.argmin(np.abs(truth.t - ti)))
        if ti >= loss["t_end"]:
            err.append(1000 * np.linalg.norm(Ti[:3, 3] - truth.T_world_camera[k, :3, 3]))
    return np.asarray(err)


def test_reference_cancels_the_bias_without_registration(sim, tmp_path):
    truth = load_truth(sim / "truth")
    loss = next(e for e in truth.faults if e["type"] == "loss")
    assert loss["magnitude_mm"] > 10          # seed 8: a 28 mm / 1 deg switching bias mid-scan
    assert _reconstruct(sim, tmp_path / "with", True, "--frame", "reference") == 0
    rep = json.loads((tmp_path / "with" / "report.json").read_text())
    assert rep["reference"]["used"] and rep["reference"]["frame_changes"] == 1
    with_ref = _after_loss_error_mm(*read_tum(tmp_path / "with" / "camera_poses.txt"), truth)
    # the camera's tracker alone, as the poses stage sees it without the reference
    s = open_session(sim / "session")
    priors = prior_poses(s, Config().poses)
    without = _after_loss_error_mm(priors.t[~priors.flags["invalid"]], priors.T_world_camera[~priors.flags["invalid"]], truth)
    assert len(with_ref) >= 3 and np.median(with_ref) < 3.0 and np.median(without) > 10
    # the exports are in the reference tracker's frame: the true reference sits at its origin
    ob = json.loads((tmp_path / "with" / "obstacles.json").read_text())
    assert ob["frame"] == "reference"
    T_world_ref = np.asarray(json.loads((sim / "truth" / "reference.json").read_text())["T_world_reference"])
    assert np.allclose(np.asarray(rep["reference"]["T_map_reference"]), T_world_ref, atol=3e-3)


def test_moving_reference_is_warned_about_and_not_used(sim, caplog):
    s = open_session(sim / "session")
    ref = s.reference_poses
    T = ref.T_tracking_tracker.copy()
    T[:, 1, 3] += np.clip((ref.t - ref.t[len(ref.t) // 3]) / 1.5, 0, 1) * 0.006     # pushed 6 mm
    s.reference_poses = PoseStream(ref.t, T, ref.valid)
    with caplog.at_level(logging.WARNING):
        view, analysis = apply_reference(s, Config())
    assert view is s and not analysis.used and "moved" in analysis.reason
    assert "reference tracker not used" in caplog.text


def test_frame_reference_without_a_reference_is_one_line_error(sim, tmp_path, capsys):
    cfg = Config()
    cfg.obstacles.frame = "reference"
    s = open_session(sim / "session")
    s.reference_poses = None
    with pytest.raises(Exception, match="frame reference needs a reference tracker"):
        apply_reference(s, cfg)
    assert _reconstruct(sim, tmp_path / "off", False, "--frame", "reference") != 0
    err = capsys.readouterr().err
    assert "frame reference" in err and "Traceback" not in err
    assert not (tmp_path / "off" / "map.ply").exists()


def test_simulated_pushed_reference_through_reconstruct_is_reported_and_not_used(tmp_path, capsys, caplog):
    """`simulate --reference-moves-mm` (bad input: the reference slid 5 mm while it tracked) through
    `reconstruct`: a warning, report.json says why it was not used, the camera poses are the single
    tracker's, and --frame reference is a one-line error before any work."""
    sim = tmp_path / "pushed"
    assert main(["simulate", str(sim), "--seed", "8", "--frames", "12", "--reference", "--reference-moves-mm", "5",
                 "--quiet"]) == 0
    push = json.loads((sim / "truth" / "reference.json").read_text())["push"]
    assert abs(1000 * np.linalg.norm(push["offset_m"]) - 5.0) < 1e-6
    with caplog.at_level(logging.WARNING):
        assert _reconstruct(sim, tmp_path / "out", True) == 0
    assert "reference tracker not used" in caplog.text
    rep = json.loads((tmp_path / "out" / "report.json").read_text())["reference"]
    assert rep["used"] is False and "moved" in rep["reason"] and rep["moved_mm"] > rep["jitter_mm"]   # by more than its noise
    t, T = read_tum(tmp_path / "out" / "camera_poses.txt")
    priors = prior_poses(open_session(sim / "session"), Config().poses)      # the camera's tracker alone
    ok = ~priors.flags["invalid"] & ~priors.flags["frozen"]
    assert np.array_equal(t, priors.t[ok]) and np.allclose(T, priors.T_world_camera[ok], atol=1e-6)
    capsys.readouterr()
    assert _reconstruct(sim, tmp_path / "ref", True, "--frame", "reference") != 0
    err = capsys.readouterr().err
    assert "frame reference" in err and "Traceback" not in err and not (tmp_path / "ref" / "map.ply").exists()
