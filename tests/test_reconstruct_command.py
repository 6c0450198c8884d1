"""`scanmap reconstruct` end to end on a small simulated scan with every tracker fault."""
import json
import shutil
import subprocess

import numpy as np
import pytest

from scanmap.cli import main


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    from devices.simulator.scan import simulate
    from scanmap.config import SimulatorConfig

    out = tmp_path_factory.mktemp("sim")
    simulate(out, SimulatorConfig(seed=4, frames=30, faults="all"))
    return out


@pytest.fixture(scope="module")
def result(sim, tmp_path_factory):
    out = tmp_path_factory.mktemp("rec")
    rc = main(["reconstruct", str(sim / "session"), "-o", str(out), "--quiet"])
    assert rc == 0
    return out


def _tum(path):
    from scanmap import geometry

    a = np.loadtxt(path, comments="#")
    return a[:, 0], geometry.T_from_pose7(a[:, 1:4], a[:, 4:8])


def test_outputs_exist_and_validate(result):
    for name in ("map.ply", "camera_poses.txt", "obstacles.sdf", "obstacles.urdf", "obstacles.xml",
                 "obstacles.scene", "obstacles.json", "report.json", "report.html", "report_top.png"):
        assert (result / name).stat().st_size > 0, name
    if shutil.which("ign"):
        r = subprocess.run(["ign", "sdf", "-k", str(result / "obstacles.sdf")], capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stdout + r.stderr
    mujoco = pytest.importorskip("mujoco")
    model = mujoco.MjModel.from_xml_string((result / "obstacles.xml").read_text())
    assert model.ngeom >= 3 and np.all(model.geom_size[:, 0] > 0)
    rep = json.loads((result / "report.json").read_text())
    assert set(rep["timings_s"]) >= {"poses", "clouds", "registration", "fusion", "obstacles", "export"}
    assert rep["map_points"] > 10000 and rep["obstacles"]["boxes"] >= 3
    html = (result / "report.html").read_text()
    assert "report_top.png" in html and "Tracker faults" in html
    # map.ply is standard PLY: another library (trimesh) reads the same points
    import trimesh

    cloud = trimesh.load(result / "map.ply")
    assert len(cloud.vertices) == rep["map_points"] and np.all(np.isfinite(cloud.vertices))


def test_faults_are_repaired(sim, result):
    from scanmap import geometry

    t, T = _tum(result / "camera_poses.txt")
    tt, Tt = _tum(sim / "truth" / "camera_poses.txt")
    idx = np.searchsorted(tt, t - 1e-6)
    d, a = geometry.pose_error(T, Tt[idx])
    rep = json.loads((result / "report.json").read_text())
    kinds = {e["kind"] for e in rep["faults"]}
    assert "loss" in kinds and kinds & {"jump", "step"}    # the simulator draws returning jumps or steps
    # the fault families (issue 11) now cover most of this 6 s recording: frames whose correction the
    # geometry cannot constrain are left out with a reason rather than fused at a guessed pose
    assert len(t) >= 0.5 * len(tt)
    left_out = [d for d in rep["pose_decisions"] if d["status"] == "rejected"]
    assert len(left_out) == len(tt) - len(t) and all(d["reason"] for d in left_out)
    # a 6 s recording (the tracker-only baseline is 20-30 mm RMSE): the bias after the loss is
    # estimated from few frames, so this is looser than the 80-frame targets (3 mm / 10 mm)
    assert np.sqrt(np.mean(d ** 2)) < 0.008 and d.max() < 0.015, (np.sqrt(np.mean(d ** 2)), d.max())
    assert np.degrees(a).mean() < 0.2


def test_failing_session_is_reported_and_others_go_on(sim, tmp_path, capsys):
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "session.json").write_text("{not json")
    out = tmp_path / "out"
    rc = main(["reconstruct", str(bad), str(sim / "session"), "-o", str(out), "--quiet",
               "--config", str(_small_config(tmp_path))])
    err = capsys.readouterr().err
    assert rc == 1
    assert "error:" in err and "bad" in err
    assert (out / sim.name / "obstacles.sdf").is_file()


def _small_config(tmp_path):
    p = tmp_path / "fast.toml"
    p.write_text("[reconstruct]\nframe_step = 4\nreport = false\n")
    return p


def test_bad_options_fail_cleanly(sim, tmp_path, capsys):
    p = tmp_path / "bad.toml"
    p.write_text("[fusion]\nvoxel_sise = 0.01\n")
    assert main(["reconstruct", str(sim / "session"), "-o", str(tmp_path / "o"), "--config", str(p)]) == 2
    assert "voxel_sise" in capsys.readouterr().err
    assert main(["reconstruct", str(tmp_path / "missing"), "-o", str(tmp_path / "o2")]) == 2


def test_demo_reconstructs_and_scores_a_sample(sim, tmp_path, capsys):
    out = tmp_path / "demo"
    cfg = tmp_path / "demo.toml"
    cfg.write_text("[reconstruct]\nreport = false\n")
    rc = main(["demo", "--sample", str(sim), "-o", str(out), "--quiet", "--config", str(cfg)])
    assert rc == 0
    scores = json.loads((out / "evaluation.json").read_text())
    assert set(scores["result"]) >= {"poses", "map", "obstacles"}, scores["result"].keys()
    assert "poses" in scores["baseline"]
    assert (out / "obstacles.sdf").is_file()
    table = capsys.readouterr().out
    assert "camera position RMSE" in table and "baseline" in table


def test_bundled_sample_is_a_usable_session_with_truth():
    from pathlib import Path

    sample = Path(__file__).resolve().parents[1] / "data_samples" / "sample"
    assert main(["info", str(sample / "session")]) == 0
    assert (sample / "truth" / "truth.json").is_file()


def test_demo_without_sample_is_a_clear_error(tmp_path, capsys):
    assert main(["demo", "--sample", str(tmp_path / "nothing"), "-o", str(tmp_path / "o")]) == 2
    assert "no sample session" in capsys.readouterr().err


def test_reconstruct_runs_the_stitching_stage(tmp_path):
    """Stitching is on by default inside reconstruct: panoramas, stitching.json and a report section."""
    import json

    from scanmap.cli import main

    sim = tmp_path / "sim"
    assert main(["simulate", str(sim), "--seed", "2", "--frames", "10", "--faults", "jumps", "--quiet"]) == 0
    out = tmp_path / "out"
    assert main(["reconstruct", str(sim / "session"), "-o", str(out)]) == 0
    stitching = json.loads((out / "stitching.json").read_text())
    assert stitching["pairs"], "no stitched pair"
    assert list((out / "panoramas").glob("*.png"))
    report = json.loads((out / "report.json").read_text())
    assert report["stitching"]["panoramas"]
    assert "Panoramas and image-based motion check" in (out / "report.html").read_text()
