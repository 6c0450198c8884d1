"""report.html: built from a result folder with a jinja2 template; a headless Chromium loads it and
draws its 3D view without a script error."""
import json
import re
import shutil
import subprocess

import numpy as np
import pytest
from export_scenes import table_scene

from pipelines.export import write_exports
from pipelines.export.ply import write_map_ply
from pipelines.fusion import FusedMap
from pipelines.reconstruct import write_tum
from pipelines.report_html import add_evaluation, box_rows, floor_frame, load_result_view, report_config, verdict, write_html
from scanmap.config import ReportConfig
from pipelines import report_view3d
from pipelines.report_view3d import decimate


def _fused(n=30_000, seed=0):
    """A floor 4 m x 3 m tilted by 3 degrees and a table top of the table scene, as a fused map."""
    rng = np.random.default_rng(seed)
    floor = np.c_[rng.uniform(-1, 3, n), rng.uniform(-1, 2, n), np.zeros(n)]
    top = np.c_[rng.uniform(0.5, 1.5, n // 5), rng.uniform(0.2, 0.8, n // 5), np.full(n // 5, 0.76)]
    p = np.r_[floor, top]
    tilt = np.radians(3.0)
    R = np.array([[1, 0, 0], [0, np.cos(tilt), -np.sin(tilt)], [0, np.sin(tilt), np.cos(tilt)]])
    normals = np.tile([0.0, 0.0, 1.0], (len(p), 1)) @ R.T
    return FusedMap(p @ R.T, normals, np.ones(len(p)), np.full(len(p), 3), np.full(len(p), 2), 0.01), R


@pytest.fixture
def result(tmp_path):
    fused, R = _fused()
    scene = table_scene()
    scene.planes[0].normal, scene.planes[0].offset = R[:, 2], 0.0
    write_map_ply(tmp_path / "map.ply", fused)
    write_exports(scene, tmp_path)
    k = 20
    t = np.arange(k) * 0.2
    T = np.tile(np.eye(4), (k, 1, 1))
    T[:, :3, 3] = np.c_[np.linspace(0, 2, k), np.full(k, -0.5), np.full(k, 1.2)]
    write_tum(tmp_path / "camera_poses.txt", t, T)
    frames = [{"index": i, "t": float(t[i]), "flags": ["jump"] if i == 5 else [], "segment": 0,
               "status": "tracker" if i != 7 else "registered", "used": True, "correction_mm": float(i % 4),
               "correction_deg": 0.01 * i, "fitness": 0.9} for i in range(k)]
    report = {"session": "sim/session", "kind": "scanmap", "frames": k, "frames_used": k, "map_points": len(fused),
              "voxel_size": 0.01, "timings_s": {"total": 1.0}, "faults": [{"kind": "jump", "t_start": 1.0,
              "t_end": 1.1, "magnitude_m": 0.012}], "segments": [], "icp_check": [], "frames_detail": frames,
              "status_counts": {"tracker": k - 1, "registered": 1},
              "obstacles": {"boxes": 3, "walls": 0, "box_volume_m3": 0.05, "margin_m": 0.012,
                            "box_list": [{"name": "table_top", "points": 1234, "kind": "box", "size": [1.2, 0.8, 0.04],
                                          "volume_m3": 0.0384, "frames": 7},
                                         {"name": "tilted", "points": 5, "kind": "box", "frames": None}]},
              "stitching": None, "files": {"map": "map.ply", "sdf": "obstacles.sdf", "urdf": "obstacles.urdf",
                                           "camera_poses": "camera_poses.txt"}, "config": {"fusion": {"voxel_size": 0.01}}}
    return tmp_path, report


def test_page_has_its_sections(result):
    out, report = result
    pictures = write_html(out, report)
    assert pictures == ["report_top.png", "report_side_x.png", "report_side_y.png", "report_corrections.png"]
    html = (out / "report.html").read_text()
    for text in ("Usable for planning", "Tracker faults", "Collision boxes (3)", 'id="view3d"', "sortable",
                 'href="obstacles.urdf"', "scanmap 0.", "Configuration", "map height [m]"):
        assert text in html, text
    assert "new THREE.WebGLRenderer" in html and not re.search(r"<script[^>]*\bsrc=", html)  # offline: JS inlined
    for p in pictures:
        assert (out / p).stat().st_size > 10_000


def test_floor_frame_levels_the_tilted_map(result):
    out, report = result
    view = load_result_view(out, report)
    assert np.percentile(np.abs(view.points_F[:, 2][view.points_F[:, 2] < 0.3]), 99) < 1e-3
    T = floor_frame([0, 0, 1], -0.5)
    np.testing.assert_allclose(T[:3, 3], [0, 0, 0.5])
    np.testing.assert_allclose(T[:3, :3], np.eye(3))


def test_box_table_joins_the_obstacles_list(result):
    out, report = result
    header, rows = box_rows(load_result_view(out, report), report)
    assert header[-3:] == ["frames", "kind", "points"]  # the scene's own columns are not repeated
    top = next(r for r in rows if r[0] == "table_top")
    assert top[-1] == 1234 and top[-3] == 7 and top[4:7] == [1.2, 0.8, 0.04]
    assert next(r for r in rows if r[0] == "tilted")[-3] == ""  # unknown stays empty, not "None"


def test_obstacles_in_another_frame_are_drawn_with_the_map(result):
    """--frame robot/floor exports the obstacles in that frame; report.json carries T_frame_map."""
    from scanmap.obstacles import ObstacleScene

    out, report = result
    before = load_result_view(out, report)
    T = np.eye(4)
    T[:3, 3] = [10.0, -2.0, 0.5]  # robot base 10 m away from the map origin
    d = json.loads((out / "obstacles.json").read_text())
    scene = ObstacleScene.from_dict(d)
    for b in scene.boxes:
        b.T_world_box = T @ b.T_world_box
    scene.planes[0].offset -= scene.planes[0].normal @ T[:3, 3]
    scene.frame = "robot"
    (out / "obstacles.json").write_text(json.dumps(scene.to_dict()))
    after = load_result_view(out, dict(report, obstacles=dict(report["obstacles"], T_frame_map=T.tolist())))
    assert after.scene_frame == "robot"
    # the same picture: heights unchanged, map, boxes and cameras where they were relative to each other
    # (the floor frame's origin is the floor point nearest the scene frame's origin, so it moves with it)
    np.testing.assert_allclose(after.points_F[:, 2], before.points_F[:, 2], atol=1e-6)
    corner_before, corner_after = before.boxes_F[0][0], after.boxes_F[0][0]
    np.testing.assert_allclose(after.points_F - corner_after, before.points_F - corner_before, atol=1e-6)
    np.testing.assert_allclose(after.cams_F - corner_after, before.cams_F - corner_before, atol=1e-6)


def test_verdict_says_why():
    good = {"frames": 10, "frames_used": 10, "map_points": 5000, "obstacles": {"boxes": 3, "margin_m": 0.01}}
    assert verdict(good, None)[0]
    bad = dict(good, frames_used=3, obstacles=None)
    usable, problems, _ = verdict(bad, None)
    assert not usable and any("3 of 10 frames" in p for p in problems) and any("no floor" in p for p in problems)
    usable, problems, _ = verdict(good, {"result": {"obstacles": {"obstacle_coverage": 0.9}}})
    assert not usable and "90.0 %" in problems[0]


def test_verdict_thresholds_come_from_the_config(result):
    out, report = result
    good = {"frames": 10, "frames_used": 6, "map_points": 5000, "obstacles": {"boxes": 3, "margin_m": 0.01}}
    assert verdict(good, None, cfg=ReportConfig())[0]
    usable, problems, _ = verdict(good, None, cfg=ReportConfig(min_used_share=0.8, min_map_points=10_000))
    assert not usable and any("6 of 10" in p for p in problems) and any("5000 points" in p for p in problems)
    # the page uses the thresholds the reconstruction ran with (report.json's config)
    assert report_config(dict(report, config={"report": {"min_map_points": 10**9}})).min_map_points == 10**9
    write_html(out, dict(report, config={"report": {"min_map_points": 10**9}}))
    assert "Not usable for planning" in (out / "report.html").read_text()
    assert report_config({"config": {"report": {"min_map_points": "many"}}}) == ReportConfig()  # warns


def test_evaluation_is_added_to_the_folder_and_the_page(result):
    out, report = result
    (out / "report.json").write_text(json.dumps(report))
    assert add_evaluation(out, {"truth": "t"}) is None          # no page yet: none is made
    write_html(out, report)
    doc = {"truth": "t", "seed": 3, "result": {"obstacles": {"obstacle_coverage": 0.9, "excess_volume_m3": 0.01}}}
    assert add_evaluation(out, doc) == out / "report.html"
    assert json.loads((out / "evaluation.json").read_text())["seed"] == 3
    html = (out / "report.html").read_text()
    assert "Not usable for planning" in html and "90.0 %" in html


def test_decimate_keeps_even_coverage():
    rng = np.random.default_rng(1)
    dense = rng.uniform(0, 1, (200_000, 3)) * [1, 1, 0.01]
    sparse = rng.uniform(0, 1, (2_000, 3)) + [2, 0, 0]
    p = np.r_[dense, sparse]
    keep = decimate(p, 10_000)
    assert len(keep) <= 10_000
    assert np.sum(keep >= len(dense)) > 0.3 * len(sparse)  # the sparse part is not crowded out


def test_page_stays_small_for_a_500k_point_map(tmp_path, result):
    out, report = result
    fused, _ = _fused(n=420_000)
    assert len(fused) >= 500_000
    write_map_ply(out / "map.ply", fused)
    write_html(out, report)
    assert (out / "report.html").stat().st_size < 10e6


def test_page_inlines_three_js_and_its_data(result):
    out, report = result
    write_html(out, report)
    page = (out / "report.html").read_text()
    assert not re.search(r"<script[^>]*\bsrc=", page)  # every script inline: works offline
    assert "Three.js Authors" in page and 'type="importmap"' in page
    data = json.loads(re.search(r'<script type="application/json" id="view3d-data">(.*?)</script>', page, re.S).group(1))
    assert data["n_boxes"] == len(data["box_text"]) > 0 and data["n_points"] <= data["n_map"]
    assert len(page) < 3e6


def _chromium():
    return next((p for p in (shutil.which(n) for n in ("chromium", "chromium-browser", "google-chrome")) if p), None)


@pytest.mark.skipif(_chromium() is None, reason="no headless Chromium (apt chromium; scripts/setup.sh installs it)")
def test_chromium_renders_the_page_and_its_3d_view(result):
    out, report = result
    write_html(out, report)
    shot = out / "screenshot.png"
    # --dump-dom prints the DOM after the load event; the module script draws before it.
    # (--virtual-time-budget is no help: with a WebGL scene it can wait forever.)
    r = subprocess.run([_chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader",
                        "--hide-scrollbars", "--window-size=1300,1800", "--enable-logging=stderr", "--v=0",
                        f"--screenshot={shot}", "--dump-dom",
                        (out / "report.html").as_uri()], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    dom = r.stdout
    assert "data-script-errors" not in dom, re.findall(r'data-script-errors="[^"]*"', dom)
    assert "Uncaught" not in r.stderr, [ln for ln in r.stderr.splitlines() if "Uncaught" in ln]
    div = re.search(r'<div[^>]*id="view3d"[^>]*>', dom).group(0)
    assert 'data-rendered="webgl"' in div, div  # a WebGL scene was drawn, not the "no WebGL" notice
    assert re.search(r'<div[^>]*id="view3d".*?<canvas', dom, re.S)
    from PIL import Image

    img = np.asarray(Image.open(shot).convert("L"), float)
    assert img.shape[1] == 1300 and img.std() > 10  # not a blank page


def test_panorama_links_survive_a_moved_result_folder(tmp_path):
    from pathlib import Path

    from pipelines.report_html import _relative

    (tmp_path / "panoramas").mkdir()
    (tmp_path / "panoramas" / "g.png").write_bytes(b"png")
    assert _relative(tmp_path, tmp_path / "panoramas" / "g.png") == "panoramas/g.png"
    assert _relative(tmp_path, Path("/was/elsewhere/panoramas/g.png")) == "panoramas/g.png"
    assert _relative(tmp_path, Path("panoramas/g.png")) == "panoramas/g.png"
