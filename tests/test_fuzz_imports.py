"""Fuzz tests (issue 19) of the folders scanmap reads but did not write itself: TUM and Redwood imports,
the truth and result folders `scanmap evaluate` scores, and the stitching output the report reads.
Seeds are small copies of the real layouts (the first lines of ../shared/data's TUM and Redwood files
when present, 16 x 12 px images). See fuzz_harness."""
from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from conftest import _find_shared
from fuzz_harness import address_space_cap, file_mutation, fuzz_settings, json_mutated, mutated, run_case

SHARED = _find_shared()
_WORK = Path(tempfile.mkdtemp(prefix="scanmap-fuzz-imports-"))
W, H = 16, 12


@pytest.fixture(autouse=True, scope="module")
def _cap():
    with address_space_cap():
        yield
    shutil.rmtree(_WORK, ignore_errors=True)


def _png(path: Path, img: np.ndarray) -> None:
    import cv2
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), img)


def _real_lines(rel: str, n: int) -> list[str] | None:
    p = SHARED / rel if SHARED else None
    return p.read_text().splitlines()[:n] if p is not None and p.is_file() else None


def _camera_json(**extra) -> str:
    return json.dumps({"fx": 13.0, "fy": 13.0, "cx": 7.5, "cy": 5.5, "width": W, "height": H, **extra})


# ---------------------------------------------------------------- TUM

def _tum_seed() -> Path:
    d = _WORK / "tum-seed"
    rng = np.random.default_rng(1)
    depth = _real_lines("tum_fr1_rpy/depth.txt", 6) or [
        "# timestamp filename", *(f"{1305031245.0 + 0.066 * i:.6f} depth/{i}.png" for i in range(4))]
    gray = _real_lines("tum_fr1_rpy/gray.txt", 6) or [
        "# timestamp filename", *(f"{1305031245.01 + 0.066 * i:.6f} gray/{i}.png" for i in range(4))]
    gt = _real_lines("tum_fr1_rpy/groundtruth.txt", 40) or [
        "# timestamp tx ty tz qx qy qz qw",
        *(f"{1305031244.99 + 0.01 * i:.4f} 1.3 {0.6 + 0.001 * i:.4f} 1.6 0.66 0.62 -0.29 -0.30" for i in range(40))]
    for listing, kind in ((depth, "depth"), (gray, "gray")):
        for line in listing:
            if line.strip() and not line.startswith("#"):
                img = rng.integers(5000, 15000, (H, W)).astype(np.uint16) if kind == "depth" else \
                    rng.integers(0, 255, (H, W)).astype(np.uint8)
                _png(d / line.split()[1], img)
    d.mkdir(parents=True, exist_ok=True)
    (d / "depth.txt").write_text("\n".join(depth) + "\n")
    (d / "gray.txt").write_text("\n".join(gray) + "\n")
    (d / "groundtruth.txt").write_text("\n".join(gt) + "\n")
    (d / "camera.json").write_text(_camera_json(distortion=[0, 0, 0, 0, 0]))
    return d


def _redwood_seed() -> Path:
    d = _WORK / "redwood-seed"
    rng = np.random.default_rng(2)
    log = _real_lines("redwood/trajectory.log", 15) or [
        ln for i in range(3) for ln in (f"{i} {i} {i + 1}", "1 0 0 0.5", "0 1 0 0.1", f"0 0 1 {0.01 * i}", "0 0 0 1")]
    d.mkdir(parents=True, exist_ok=True)
    (d / "trajectory.log").write_text("\n".join(log) + "\n")
    (d / "camera_primesense.json").write_text(json.dumps(
        {"width": W, "height": H, "intrinsic_matrix": [13.0, 0, 0, 0, 13.0, 0, 7.5, 5.5, 1]}))
    for i in range(3):
        _png(d / "depth" / f"{i:06d}.png", rng.integers(500, 3000, (H, W)).astype(np.uint16))
    return d


_TUM = _tum_seed()
_REDWOOD = _redwood_seed()
_TUM_FILES = ["depth.txt", "gray.txt", "groundtruth.txt", "camera.json"]
_REDWOOD_FILES = ["trajectory.log", "camera_primesense.json", "depth/000001.png"]


def _folder_case(seed: Path, which: str, data: bytes):
    from scanmap.session import open_session

    d = _WORK / "case"
    shutil.rmtree(d, ignore_errors=True)
    shutil.copytree(seed, d)
    (d / which).write_bytes(data)
    s = open_session(d)
    for f in s.iter_frames():
        assert f.depth_m.shape == (s.camera.height, s.camera.width)
    s.camera_poses_prior()


@fuzz_settings(ci_examples=15)
@given(st.data())
def test_fuzz_tum_import(data):
    which = data.draw(st.sampled_from(_TUM_FILES))
    seed = (_TUM / which).read_bytes()
    run_case("tum import", _folder_case, _TUM, which, data.draw(file_mutation(which, seed)))


@fuzz_settings(ci_examples=15)
@given(st.data())
def test_fuzz_redwood_import(data):
    which = data.draw(st.sampled_from(_REDWOOD_FILES))
    seed = (_REDWOOD / which).read_bytes()
    run_case("redwood import", _folder_case, _REDWOOD, which, data.draw(file_mutation(which, seed)))


# ---------------------------------------------------------------- truth and result folders (scanmap evaluate)

def _truth_seed() -> tuple[Path, Path]:
    from devices.simulator.scene import Obstacle, Part
    from devices.simulator.truth import TRUTH_FORMAT, TRUTH_VERSION, dumps_compact, write_labelled_ply
    from scanmap import geometry
    from scanmap.obstacles import Box, Cylinder, ObstacleScene
    from scanmap.trajectory import write_tum

    truth, result = _WORK / "truth", _WORK / "result"
    truth.mkdir()
    result.mkdir()
    rng = np.random.default_rng(3)
    t = 0.2 * np.arange(12)
    T = geometry.make_T(np.eye(3)[None].repeat(12, 0), np.c_[0.1 * t, 0 * t, 1 + 0 * t])
    T_box = geometry.make_T(np.eye(3), [1.0, 0.5, 0.3])
    T_cyl = geometry.make_T(np.eye(3), [-0.8, 0.2, 0.4])
    obstacles = [Obstacle(1, "crate", "box", [Part("box", T_box, size=np.array([0.4, 0.3, 0.6]))]),
                 Obstacle(2, "drum", "pedestal", [Part("cylinder", T_cyl, radius=0.2, length=0.8)])]
    pts = np.r_[rng.uniform(-2, 2, (300, 3)) * [1, 1, 0], T_box[:3, 3] + rng.uniform(-0.2, 0.2, (200, 3))]
    labels = np.r_[np.zeros(300, int), np.ones(200, int)]
    write_tum(truth / "camera_poses.txt", t, T)
    write_labelled_ply(truth / "surface_samples.ply", pts, labels)
    (truth / "obstacles.json").write_text(dumps_compact({"obstacles": [o.to_dict() for o in obstacles]}))
    (truth / "faults.json").write_text(json.dumps({"events": [
        {"type": "jump", "t_start": 0.5, "t_end": 0.7}, {"type": "loss", "t_start": 1.2, "t_end": 1.5}]}))
    (truth / "truth.json").write_text(dumps_compact({
        "format": TRUTH_FORMAT, "version": TRUTH_VERSION, "seed": 3, "session": "../session",
        "settings": {"faults": "all", "latency_ms": 2.0},
        "files": {"camera_poses": "camera_poses.txt", "surface_samples": "surface_samples.ply",
                  "obstacles": "obstacles.json", "faults": "faults.json", "mesh": "scene.ply"}}))
    write_tum(result / "camera_poses.txt", t[1:] + 1e-4, T[1:] @ geometry.make_T(np.eye(3), [0.002, 0, 0]))
    scene = ObstacleScene([Box("b0", T_box, [0.42, 0.33, 0.61])], [], [Cylinder("c0", T_cyl, 0.21, 0.8)], [])
    (result / "obstacles.json").write_text(json.dumps(scene.to_dict()))
    (result / "obstacles.sdf").write_text(
        '<?xml version="1.0"?>\n<sdf version="1.9"><world name="w"><model name="m"><static>true</static>'
        '<pose>0 0 0 0 0 0.1</pose><link name="l"><pose>1 0.5 0.3 0 0 0</pose><collision name="c">'
        '<geometry><box><size>0.4 0.3 0.6</size></box></geometry></collision><collision name="d">'
        '<pose>-1.8 -0.3 0.1 0 0 0</pose><geometry><cylinder><radius>0.2</radius><length>0.8</length>'
        '</cylinder></geometry></collision></link></model></world></sdf>\n')
    return truth, result


_TRUTH, _RESULT = _truth_seed()
_TRUTH_FILES = ["truth.json", "camera_poses.txt", "surface_samples.ply", "obstacles.json", "faults.json"]
_RESULT_FILES = ["camera_poses.txt", "obstacles.json", "obstacles.sdf"]


def _evaluate(result, truth):
    # evaluate() without the map part (it reads the truth's mesh with Open3D); the volume grid at 2e4
    # samples instead of 1e6 keeps a case within milliseconds, the bound is the same code
    from pipelines.evaluate import obstacle_metrics, pose_metrics

    if result.t is not None:
        pose_metrics(result.t, result.T_map_camera, truth.t, truth.T_world_camera, truth.frame_segments())
    if result.obstacles is not None:
        obstacle_metrics(result.obstacles, truth, max_samples=20_000)


def _truth_case(which: str, data: bytes):
    from devices.simulator.truth import load_truth
    from pipelines.evaluate import load_result

    d = _WORK / "truth-case"
    shutil.rmtree(d, ignore_errors=True)
    shutil.copytree(_TRUTH, d)
    (d / which).write_bytes(data)
    _evaluate(load_result(_RESULT), load_truth(d))


def _result_case(which: str, data: bytes):
    from devices.simulator.truth import load_truth
    from pipelines.evaluate import load_result

    d = _WORK / "result-case"
    shutil.rmtree(d, ignore_errors=True)
    shutil.copytree(_RESULT, d)
    if which == "obstacles.sdf":
        (d / "obstacles.json").unlink()     # the JSON is read first when both exist
    (d / which).write_bytes(data)
    _evaluate(load_result(d), load_truth(_TRUTH))


@fuzz_settings(ci_examples=15)
@given(st.data())
def test_fuzz_truth_folder(data):
    which = data.draw(st.sampled_from(_TRUTH_FILES))
    seed = (_TRUTH / which).read_bytes()
    run_case("truth folder", _truth_case, which, data.draw(file_mutation(which, seed)))


@fuzz_settings(ci_examples=15)
@given(st.data())
def test_fuzz_result_folder(data):
    which = data.draw(st.sampled_from(_RESULT_FILES))
    seed = (_RESULT / which).read_bytes()
    run_case("evaluation result folder", _result_case, which, data.draw(file_mutation(which, seed)))


# ---------------------------------------------------------------- stitching output (report)

_STITCHING = json.dumps({
    "format": "scanmap-stitching", "version": 1, "session": "s",
    "camera": {"K": [[13.0, 0, 7.5], [0, 13.0, 5.5], [0, 0, 1]], "width": W, "height": H, "pixels": "as recorded"},
    "groups": [{"id": 0, "frames": [0, 1, 2], "left_out": {"3": "misaligned"},
                "panoramas": [{"path": "panoramas/group_000.png", "frames": [0, 1, 2], "reference": 1,
                               "gains": {"0": 1.0, "1": 0.98}}]}],
    "merged": [{"id": 0, "groups": [0], "frames": [0, 1, 2], "reference": 1, "path": "panoramas/merged_000.png",
                "left_out": {}, "gains": {}}],
    "pairs": [{"i": 0, "j": 1, "inliers": 120, "consistency": {"rotation_deg": 0.3, "translation_mm": 2.1,
                                                               "flagged": False}},
              {"i": 1, "j": 2, "inliers": 80}],
    "rejected": [{"i": 0, "j": 2, "reason": "few inliers"}],
    "consistency": {"pairs_checked": 1, "pairs_flagged": 0}, "frames_flagged": {"2": 1}}, indent=1).encode()


def _stitching_case(data: bytes):
    from pipelines.stitching.run import report_items

    d = _WORK / "stitch-case"
    d.mkdir(exist_ok=True)
    (d / "stitching.json").write_bytes(data)
    items = report_items(d)
    json.dumps(items)           # the report embeds it
    for p in items["panoramas"]:
        assert Path(p).resolve().is_relative_to(d.resolve()), p


@fuzz_settings(ci_examples=30)
@given(st.one_of(mutated([_STITCHING], max_ops=10), json_mutated(_STITCHING, max_ops=6)))
def test_fuzz_stitching_json(data):
    run_case("stitching json", _stitching_case, data)
