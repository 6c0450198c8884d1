import json

import numpy as np
import pytest

from devices.simulator.scan import obstacle_planning_scene, simulate
from devices.simulator.scenes import make_scene
from devices.simulator.truth import load_truth
from scanmap.trajectory import read_tum, write_tum
from pipelines.evaluate import (evaluate, load_result, load_sdf_obstacles, obstacle_metrics, pose_metrics)
from scanmap import geometry
from scanmap.config import SimulatorConfig
from scanmap.errors import ScanmapError
from scanmap.obstacles import Box, ObstacleScene

pytest.importorskip("open3d")


@pytest.fixture(scope="module")
def truth(tmp_path_factory):
    out = tmp_path_factory.mktemp("ev") / "scan"
    simulate(out, SimulatorConfig(seed=6, frames=8, faults="all"))
    return load_truth(out / "truth")


def test_pose_metrics_known_errors():
    t = np.arange(10) * 0.2
    T = np.tile(np.eye(4), (10, 1, 1))
    T[:, 0, 3] = t
    m = pose_metrics(t, T, t, T)
    assert m["position_rmse_mm"] == 0 and m["rotation_max_deg"] == pytest.approx(0, abs=1e-6)
    off = T.copy()
    off[:, 1, 3] += 0.01
    off[3, :3, :3] = geometry.exp_se3(np.array([0, 0, 0, 0, 0, np.radians(2)]))[:3, :3]
    m = pose_metrics(t + 1e-4, off, t, T)                # timestamps match within 2 ms
    assert m["position_rmse_mm"] == pytest.approx(10) and m["position_max_mm"] == pytest.approx(10)
    assert m["rotation_max_deg"] == pytest.approx(2) and m["rotation_mean_deg"] == pytest.approx(0.2)
    m = pose_metrics(t[::2], T[::2], t, T)                # missing frames are counted, not scored
    assert (m["frames_posed"], m["frames_total"]) == (5, 10)
    assert pose_metrics(t + 0.05, T, t, T)["frames_posed"] == 0


def test_perfect_result_scores_perfectly(truth, tmp_path):
    import open3d as o3d

    res = tmp_path / "perfect"
    res.mkdir()
    write_tum(res / "camera_poses.txt", truth.t, truth.T_world_camera)
    o3d.io.write_point_cloud(str(res / "map.ply"), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(truth.samples)))
    (res / "obstacles.json").write_text(json.dumps(obstacle_planning_scene(make_scene(6)).to_dict()))
    m = evaluate(load_result(res), truth)
    assert m["poses"]["frames_posed"] == 8 and m["poses"]["position_max_mm"] < 1e-3
    assert m["map"]["accuracy_median_mm"] < 0.1 and m["map"]["completeness_1cm"] == 1.0
    ob = m["obstacles"]
    assert ob["obstacle_coverage"] == 1.0
    assert ob["box_volume_m3"] == pytest.approx(ob["true_obstacle_volume_m3"], rel=0.1)
    assert ob["excess_volume_m3"] < 0.01 * ob["true_obstacle_volume_m3"]


def test_bad_boxes_score_badly(truth):
    # one box over the whole cell: everything covered, but a huge excess volume
    hx, hy = truth.meta["cell"]["half_extent_m"]
    big = ObstacleScene(boxes=[Box("all", geometry.make_T(np.eye(3), [0, 0, 1.0]), [2 * hx + 0.2, 2 * hy + 0.2, 2.5])])
    m = obstacle_metrics(big, truth)
    assert m["obstacle_coverage"] > 0.99 and m["excess_volume_m3"] > 10 * m["true_obstacle_volume_m3"] * 0.5
    # a tiny box somewhere empty: nothing covered, all of it excess
    tiny = ObstacleScene(boxes=[Box("t", geometry.make_T(np.eye(3), [hx - 0.3, hy - 0.3, 2.8]), [0.2, 0.2, 0.2])])
    m = obstacle_metrics(tiny, truth)
    assert m["obstacle_coverage"] == 0 and m["box_volume_m3"] == pytest.approx(0.008, rel=0.05)
    assert m["excess_volume_m3"] == pytest.approx(m["box_volume_m3"])


def test_overlapping_boxes_count_once(truth):
    b = Box("a", np.eye(4), [0.4, 0.4, 0.4])
    m1 = obstacle_metrics(ObstacleScene(boxes=[b]), truth)
    m2 = obstacle_metrics(ObstacleScene(boxes=[b, Box("b", np.eye(4), [0.4, 0.4, 0.4])]), truth)
    assert m2["box_volume_m3"] == pytest.approx(m1["box_volume_m3"])


SDF = """<?xml version="1.0"?>
<sdf version="1.9"><world name="cell">
 <model name="obstacles"><static>true</static><pose>1 0 0 0 0 0</pose>
  <link name="l"><pose>0 0 0.5 0 0 1.5707963267948966</pose>
   <collision name="c"><pose>0.1 0 0 0 0 0</pose><geometry><box><size>0.2 0.4 1.0</size></box></geometry></collision>
   <collision name="p"><geometry><cylinder><radius>0.3</radius><length>0.8</length></cylinder></geometry></collision>
   <visual name="v"><geometry><box><size>9 9 9</size></box></geometry></visual>
  </link></model></world></sdf>"""


def test_sdf_obstacles_are_read_with_composed_poses():
    sc = load_sdf_obstacles(SDF)
    assert len(sc.boxes) == 1 and len(sc.cylinders) == 1          # visuals ignored
    b = sc.boxes[0]
    assert np.allclose(b.size, [0.2, 0.4, 1.0])
    # link yawed 90 deg: the collision's +0.1 m along link x lands along world y
    assert np.allclose(b.center, [1.0, 0.1, 0.5], atol=1e-9)
    assert np.allclose(sc.cylinders[0].T_world_cyl[:3, 3], [1.0, 0.0, 0.5])
    with pytest.raises(ScanmapError, match="not valid XML"):
        load_sdf_obstacles("<sdf><world>")
    with pytest.raises(ScanmapError, match="6 finite numbers"):
        load_sdf_obstacles(SDF.replace("<pose>1 0 0 0 0 0</pose>", "<pose>1 0 nan</pose>"))


def test_bad_inputs_give_one_line_errors(truth, tmp_path):
    with pytest.raises(ScanmapError, match="no truth.json"):
        load_truth(tmp_path)
    with pytest.raises(ScanmapError, match="does not exist"):
        load_result(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ScanmapError, match="has none of"):
        load_result(tmp_path / "empty")
    (tmp_path / "bad.txt").write_text("# c\n0.0 1 2 3 0 0 0 1\n0.2 1 2 nan 0 0 0 1\n")
    with pytest.raises(ScanmapError, match="bad.txt:3"):
        read_tum(tmp_path / "bad.txt")
    (tmp_path / "bad.txt").write_text("0.0 1 2 3 0 0 0\n")
    with pytest.raises(ScanmapError, match="8 finite numbers"):
        read_tum(tmp_path / "bad.txt")
    # a truncated surface sample file
    broken = tmp_path / "t"
    broken.mkdir()
    for f in truth.path.iterdir():
        (broken / f.name).write_bytes(f.read_bytes())
    data = (broken / "surface_samples.ply").read_bytes()
    (broken / "surface_samples.ply").write_bytes(data[: len(data) // 2])
    with pytest.raises(ScanmapError, match="truncated"):
        load_truth(broken)


def test_sdf_from_the_exporter_round_trips():
    export = pytest.importorskip("pipelines.export.sdf")
    scene = obstacle_planning_scene(make_scene(2))
    back = load_sdf_obstacles(export.export_sdf(scene))
    assert len(back.boxes) == len(scene.boxes) and len(back.cylinders) == len(scene.cylinders)
    for a, b in zip(scene.boxes, back.boxes):
        assert np.allclose(a.size, b.size, atol=1e-5)
        assert np.allclose(a.corners()[np.lexsort(a.corners().T)], b.corners()[np.lexsort(b.corners().T)], atol=1e-4)


def test_pose_errors_by_tracker_condition(truth):
    seg = truth.frame_segments()
    assert set(seg) == {"clean", "jump", "frozen", "loss", "after_loss"}
    stack = np.stack(list(seg.values()))
    assert np.all(stack.sum(axis=0) == 1)           # every frame in exactly one segment
    m = pose_metrics(truth.t, truth.T_world_camera, truth.t, truth.T_world_camera, seg)
    assert sum(v["frames"] for v in m["by_segment"].values()) == len(truth.t)
    for v in m["by_segment"].values():
        if v["frames_posed"]:
            assert v["position_rmse_mm"] < 1e-6


def test_pose_errors_by_step_kind():
    """Frames exposed inside an unreturned step are scored per kind (faults.json's step_kind; a step
    without one, from an older file, is a device offset); no steps, no entry."""
    from types import SimpleNamespace
    from pipelines.evaluate import step_kind_segments
    t = np.arange(20) * 0.2 + 0.15                     # stored times; exposure = t - latency (mid-steps)
    faults = [{"type": "step", "t_start": 1.0, "t_end": 2.0, "step_kind": "frame"},
              {"type": "step", "t_start": 3.0, "t_end": 4.0}, {"type": "jump", "t_start": 0.0, "t_end": 4.0}]
    tr = SimpleNamespace(t=t, meta={"settings": {"latency_ms": 50.0}}, faults=faults)
    seg = step_kind_segments(tr)
    assert np.array_equal(np.flatnonzero(seg["frame"]), np.arange(5, 10))
    assert np.array_equal(np.flatnonzero(seg["device"]), np.arange(15, 20))
    assert step_kind_segments(SimpleNamespace(t=t, meta={}, faults=faults[2:])) == {}
    T = np.tile(np.eye(4), (20, 1, 1))
    off = T.copy()
    off[5:10, 0, 3] = 0.004
    tr.T_world_camera, tr.frame_segments = T, dict
    from pipelines.evaluate import ResultData
    ev = evaluate(ResultData(t, off, None, None, "test"), tr)
    assert ev["poses"]["by_step_kind"]["frame"]["position_rmse_mm"] == pytest.approx(4.0)
    assert ev["poses"]["by_step_kind"]["device"]["position_rmse_mm"] == pytest.approx(0.0)
