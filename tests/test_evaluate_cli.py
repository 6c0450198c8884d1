import json

import numpy as np
import pytest

from devices.simulator.scan import simulate
from devices.simulator.truth import load_truth
from scanmap.trajectory import read_tum
from pipelines.baseline import tracker_baseline
from scanmap.cli import main
from scanmap.config import SimulatorConfig
from scanmap.session import open_session

pytest.importorskip("open3d")


@pytest.fixture(scope="module")
def scans(tmp_path_factory):
    root = tmp_path_factory.mktemp("evcli")
    simulate(root / "none", SimulatorConfig(seed=8, frames=10, faults="none", jitter_mm=0.2))
    simulate(root / "all", SimulatorConfig(seed=8, frames=10, faults="all"))
    return root


def test_baseline_without_faults_is_close_to_truth(scans):
    base = tracker_baseline(open_session(scans / "none" / "session"))
    assert len(base.t) == 10 == base.frames_total and len(base.points) > 10000
    truth = load_truth(scans / "none" / "truth")
    d = np.linalg.norm(base.T_map_camera[:, :3, 3] - truth.T_world_camera[:, :3, 3], axis=1)
    assert d.max() < 2e-3


def test_evaluate_baseline_only_prints_and_writes_json(scans, tmp_path, capsys):
    out = tmp_path / "b.json"
    rc = main(["evaluate", "--truth", str(scans / "all" / "truth"), "--baseline-only", "--json", str(out),
               "--save-baseline", str(tmp_path / "base")])
    assert rc == 0
    table = capsys.readouterr().out
    assert "camera position RMSE (mm)" in table and "baseline" in table
    doc = json.loads(out.read_text())
    assert doc["faults"] == "all" and doc["seed"] == 8
    b = doc["baseline"]
    assert b["poses"]["frames_total"] == 10
    assert 0 < b["map"]["accuracy_median_mm"] < 30
    assert 0.5 < b["map"]["completeness_2cm"] <= 1
    assert "obstacles" not in b                       # the baseline has no boxes
    t, T = read_tum(tmp_path / "base" / "camera_poses.txt")
    assert len(t) == b["poses"]["frames_posed"] and (tmp_path / "base" / "map.ply").exists()


def test_evaluate_result_beside_baseline(scans, tmp_path, capsys):
    """The truth's own poses as a result: it must beat the tracker-only baseline under faults."""
    import shutil

    res = tmp_path / "res"
    res.mkdir()
    shutil.copy(scans / "all" / "truth" / "camera_poses.txt", res / "camera_poses.txt")
    (res / "obstacles.sdf").write_text(
        '<sdf version="1.9"><model name="m"><link name="l"><collision name="c"><pose>0 0 0.5 0 0 0</pose>'
        '<geometry><box><size>0.5 0.5 1</size></box></geometry></collision></link></model></sdf>')
    rc = main(["evaluate", str(res), "--truth", str(scans / "all" / "truth"), "--json", "-"])
    assert rc == 0
    cap = capsys.readouterr()
    doc = json.loads(cap.out)
    assert "result" in cap.err and "baseline" in cap.err           # the table goes to stderr with --json -
    assert doc["result"]["poses"]["position_max_mm"] < 1e-3
    assert doc["result"]["obstacles"]["box_volume_m3"] == pytest.approx(0.25, rel=0.01)
    assert doc["baseline"]["poses"]["frames_posed"] <= 10
    # the scores are kept beside the result (report.html shows them when the folder has one)
    assert json.loads((res / "evaluation.json").read_text())["result"]["poses"]["position_max_mm"] < 1e-3


def test_evaluate_errors(scans, tmp_path, capsys):
    assert main(["evaluate", "--truth", str(scans / "all" / "truth")]) == 2
    assert "--baseline-only" in capsys.readouterr().err
    assert main(["evaluate", str(tmp_path), "--truth", str(tmp_path)]) == 2
    assert "no truth.json" in capsys.readouterr().err
    assert main(["evaluate", str(tmp_path / "missing"), "--truth", str(scans / "all" / "truth"), "--no-baseline"]) == 2
    assert "does not exist" in capsys.readouterr().err
