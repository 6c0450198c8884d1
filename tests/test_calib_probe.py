"""Pivot calibration and probed obstacles (synthetic probe with a known tip and known shapes)."""
import json
import math
import shutil
import subprocess

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipelines.calibration.pivot import detect_rests, fit_sphere, pivot_calibration, tip_positions
from pipelines.calibration.probe import (box_from_points, build_scene, cylinder_from_points, parse_points_csv,
                                         plane_from_points, sphere_from_points, transform_scene)
from scanmap import geometry as g
from scanmap.cli import main
from scanmap.errors import ScanmapError
from scanmap.obstacles import Box, ObstacleScene
from scanmap.session import PoseStream, write_poses_csv

TIP = np.array([0.01, -0.02, 0.15])          # tip on the tracker, 15 cm out


def pivot_poses(rng, pivot, n=200, noise_mm=0.3, max_tilt_deg=35):
    """Tracker poses with the tip resting at `pivot`: the probe swung in a cone about the vertical."""
    rv = rng.normal(size=(n, 3))
    rv[:, 2] *= 3
    rv = rv / np.linalg.norm(rv, axis=1, keepdims=True) * np.radians(rng.uniform(0, max_tilt_deg, n))[:, None]
    R = (Rotation.from_rotvec(rv) * Rotation.from_euler("x", 180, degrees=True)).as_matrix()
    t = pivot - np.einsum("nij,j->ni", R, TIP) + rng.normal(0, noise_mm * 1e-3, (n, 3))
    return g.make_T(R, t)


def test_pivot_recovers_tip_and_divot():
    rng = np.random.default_rng(0)
    pivot = np.array([0.4, 0.1, 0.8])
    res = pivot_calibration(pivot_poses(rng, pivot))
    assert np.linalg.norm(res.p_tracker_tip - TIP) < 0.5e-3
    assert np.linalg.norm(res.p_tracking_pivot - pivot) < 0.5e-3
    assert 0.2 < res.rms_mm < 0.8           # the 0.3 mm tracker noise shows as tip scatter
    with pytest.raises(ScanmapError, match="turned only"):
        pivot_calibration(pivot_poses(rng, pivot, max_tilt_deg=3))


def test_sphere_fit():
    rng = np.random.default_rng(1)
    d = rng.normal(size=(30, 3))
    p = np.array([1, 2, 3]) + 0.2 * d / np.linalg.norm(d, axis=1, keepdims=True)
    c, r, rms = fit_sphere(p)
    assert np.allclose(c, [1, 2, 3], atol=1e-9) and abs(r - 0.2) < 1e-9 and rms < 1e-9
    with pytest.raises(ScanmapError, match="coplanar"):
        fit_sphere(np.c_[rng.normal(size=(10, 2)), np.zeros(10)])


def _box_truth():
    R = Rotation.from_euler("zyx", [30, 5, -3], degrees=True).as_matrix()
    return Box("b", g.make_T(R, [0.5, -0.2, 0.3]), np.array([0.4, 0.3, 0.2]))


def test_box_from_four_points():
    b = _box_truth()
    R, c, s = b.T_world_box[:3, :3], b.center, b.size
    corner = c + R @ (-s / 2)
    p = np.array([corner, corner + R[:, 0] * s[0],
                  corner + R[:, 1] * s[1] + R[:, 0] * 0.13,          # anywhere on the far base edge
                  corner + R[:, 2] * s[2] + R @ [0.1, 0.05, 0]])     # anywhere on the top
    got = box_from_points(p, "b")
    assert np.allclose(got.center, c, atol=1e-9) and np.allclose(got.size, s, atol=1e-9)
    assert np.allclose(np.sort(got.corners(), axis=0), np.sort(b.corners(), axis=0), atol=1e-9)
    # the same box probed from its top face down, with a margin
    p2 = p.copy()
    p2[:3] += R[:, 2] * s[2]
    p2[3] = corner + R @ [0.2, 0.1, 0]
    got = box_from_points(p2, "b", margin=0.01)
    assert np.allclose(got.center, c, atol=1e-9) and np.allclose(got.size, s + 0.02, atol=1e-9)
    assert np.linalg.det(got.T_world_box[:3, :3]) > 0
    with pytest.raises(ScanmapError, match="base plane"):
        box_from_points(np.array([corner, p[1], p[2], p[2] + R[:, 0] * 0.01]), "flat")


def test_plane_sphere_cylinder_with_probe_noise():
    rng = np.random.default_rng(2)
    noise = lambda n: rng.normal(0, 0.2e-3, (n, 3))
    floor = plane_from_points(np.array([[0, 0, 0.01], [0, 1, 0.01], [1, 0, 0.01]]), "floor")  # clockwise from above
    assert np.allclose(floor.normal, [0, 0, 1]) and abs(floor.offset + 0.01) < 1e-12
    wall = plane_from_points(np.array([[2, 0, 0], [2, 1, 0], [2, 0, 1]]) + noise(3), "wall")
    assert wall.normal @ [1, 0, 0] > 0.999        # a vertical plane keeps the right-hand rule of its points
    d = rng.normal(size=(12, 3))
    sp = sphere_from_points(np.array([0.3, 0.3, 1.0]) + 0.1 * d / np.linalg.norm(d, axis=1, keepdims=True) + noise(12))
    assert np.linalg.norm(sp.center - [0.3, 0.3, 1.0]) < 1e-3 and abs(sp.radius - 0.1) < 1e-3
    # a tilted post: two rings of four points
    R = Rotation.from_euler("xy", [20, -10], degrees=True).as_matrix()
    ang = np.radians([0, 90, 180, 270, 45, 135, 225, 315])
    hz = np.r_[np.full(4, -0.4), np.full(4, 0.35)]
    local = np.c_[0.06 * np.cos(ang), 0.06 * np.sin(ang), hz]
    cyl = cylinder_from_points(local @ R.T + [1.0, 0.5, 0.6] + noise(8), "post")
    assert abs(cyl.radius - 0.06) < 1e-3 and abs(cyl.length - 0.75) < 2e-3
    assert abs(cyl.T_world_cyl[:3, 2] @ R[:, 2]) > 0.9999
    mid = np.array([1.0, 0.5, 0.6]) + R[:, 2] * (-0.025)
    assert np.linalg.norm(cyl.T_world_cyl[:3, 3] - mid) < 1e-3


def _probe_stream(points, rng, tip=TIP, rate=100.0, rest_s=1.0, move_s=0.8):
    """A probe stream resting at each point in turn, moving (and turning) in between."""
    ts, Ts = [], []
    t = 0.0
    R_prev = Rotation.identity()
    prev = points[0] + [0, 0, 0.1]
    for p in points:
        for k in range(int(move_s * rate)):
            a = (k + 1) / (move_s * rate)
            pos = prev + a * (p - prev) + np.array([0, 0, 0.05 * math.sin(math.pi * a)])
            Rm = Rotation.from_euler("z", 20 * a, degrees=True) * R_prev
            ts.append(t); Ts.append(g.make_T(Rm.as_matrix(), pos - Rm.as_matrix() @ tip)); t += 1 / rate
        R_prev = Rotation.from_euler("z", 20, degrees=True) * R_prev
        for k in range(int(rest_s * rate)):
            Rm = Rotation.from_rotvec(rng.normal(0, 0.002, 3)) * R_prev
            ts.append(t); Ts.append(g.make_T(Rm.as_matrix(), p - Rm.as_matrix() @ tip + rng.normal(0, 2e-4, 3)))
            t += 1 / rate
        prev = p
    return np.array(ts), np.array(Ts)


def test_rests_are_the_probed_points():
    rng = np.random.default_rng(3)
    pts = np.array([[0, 0, 0], [0.3, 0, 0], [0.3, 0.2, 0.0], [0.1, 0.1, 0.25]], float)
    t, T = _probe_stream(pts, rng)
    p = tip_positions(T, TIP)
    rests = detect_rests(t, p, 0.5, 1e-3)
    assert len(rests) == 4
    got = np.array([np.median(p[a:b], axis=0) for a, b in rests])
    assert np.abs(got - pts).max() < 0.5e-3


def test_cli_pivot_points_build_merge_and_cell_frame(tmp_path):
    rng = np.random.default_rng(4)
    T = pivot_poses(rng, np.array([0.2, 0.2, 0.5]), n=300)
    write_poses_csv(tmp_path / "pivot.csv", PoseStream(np.arange(len(T)) / 100.0, T, np.ones(len(T), bool)))
    assert main(["probe", "pivot", str(tmp_path / "pivot.csv"), "-o", str(tmp_path / "tip.json")]) == 0
    tip = json.loads((tmp_path / "tip.json").read_text())
    assert np.linalg.norm(np.array(tip["p_tracker_tip"]) - TIP) < 1e-3
    b = _box_truth()
    R, s = b.T_world_box[:3, :3], b.size
    corner = b.center + R @ (-s / 2)
    box_pts = [corner, corner + R[:, 0] * s[0], corner + R[:, 1] * s[1], corner + R[:, 2] * s[2] + R[:, 0] * 0.1]
    floor_pts = [[-1, -1, 0], [1, -1, 0], [0, 1, 0]]
    t, Tp = _probe_stream(np.array(box_pts + floor_pts, float), rng)
    write_poses_csv(tmp_path / "probe.csv", PoseStream(t, Tp, np.ones(len(t), bool)))
    pts_csv = tmp_path / "points.csv"
    assert main(["probe", "points", str(tmp_path / "probe.csv"), "--tip", str(tmp_path / "tip.json"),
                 "-o", str(pts_csv), "--layout", "table:box", "floor:plane"]) == 0
    groups = parse_points_csv(pts_csv.read_text())
    assert [(o, k, len(p)) for o, k, p in groups] == [("table", "box", 4), ("floor", "plane", 3)]
    scanned = ObstacleScene(boxes=[Box("scanned_cabinet", np.eye(4), [0.5, 0.5, 1.0])])
    (tmp_path / "scanned.json").write_text(json.dumps(scanned.to_dict()))
    T_base_vr = g.make_T(Rotation.from_euler("z", 90, degrees=True).as_matrix(), [1.0, 0.0, -0.2])
    (tmp_path / "cal.json").write_text(json.dumps({"T_base_vr": T_base_vr.tolist()}))
    out = tmp_path / "out"
    assert main(["probe", "build", str(pts_csv), "-o", str(out), "--merge", str(tmp_path / "scanned.json"),
                 "--cal", str(tmp_path / "cal.json")]) == 0
    scene = ObstacleScene.from_dict(json.loads((out / "obstacles.json").read_text()))
    assert scene.frame == "robot_base" and {x.name for x in scene.boxes} == {"scanned_cabinet", "table"}
    table = next(x for x in scene.boxes if x.name == "table")
    assert np.linalg.norm(table.center - g.transform_points(T_base_vr, b.center[None])[0]) < 1e-3
    assert np.allclose(table.size, s, atol=1.5e-3)
    assert np.allclose(scene.planes[0].normal, [0, 0, 1], atol=1e-3) and abs(scene.planes[0].offset - 0.2) < 1e-3
    assert (out / "obstacles.sdf").is_file() and (out / "obstacles.urdf").is_file()
    if shutil.which("ign"):
        r = subprocess.run(["ign", "sdf", "-k", str(out / "obstacles.sdf")], capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stdout + r.stderr


def test_transform_scene_keeps_plane_points():
    T = g.make_T(Rotation.from_euler("xyz", [10, 20, 30], degrees=True).as_matrix(), [0.1, 0.2, 0.3])
    sc = build_scene([("f", "plane", np.array([[0, 0, 0.5], [1, 0, 0.5], [0, 1, 0.5]]))])
    out = transform_scene(sc, T, "cell")
    x = g.transform_points(T, np.array([[0.3, 0.7, 0.5]]))[0]
    assert abs(out.planes[0].normal @ x + out.planes[0].offset) < 1e-12


def test_bad_points_file(tmp_path, capsys):
    f = tmp_path / "p.csv"
    f.write_text("object,kind,x,y,z\nt,box,0,0,0\nt,box,1,0,0\nt,box,1,1,0\n")
    assert main(["probe", "build", str(f), "-o", str(tmp_path / "o")]) == 2
    assert "exactly 4 points" in capsys.readouterr().err
    f.write_text("object,kind,x,y,z\np1,,0,0,0\n")
    assert main(["probe", "build", str(f), "-o", str(tmp_path / "o")]) == 2
    assert "unknown kind" in capsys.readouterr().err
