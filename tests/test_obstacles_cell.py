"""The cell around the obstacles: exports in the robot base frame, the workspace crop, OctoMap and
binvox occupancy, the robot carved out of its own map, and one-line errors for bad cell files."""
import json
from types import SimpleNamespace

import numpy as np
import pytest

from pipelines.obstacles.stage import export_obstacles, run_obstacles
from scanmap.camera import CameraModel
from scanmap.config import Config
from scanmap.errors import ScanmapError
from scanmap.geometry import make_T, transform_points
from scipy.spatial.transform import Rotation
from test_reconstruct_obstacles import _box_surface

T_BASE_VR = make_T(Rotation.from_euler("zyx", [35, 2, -1], degrees=True).as_matrix(), [0.4, -1.2, 0.05])


def _scene(rng):
    floor = np.c_[rng.uniform(-1.6, 1.6, (12000, 2)), np.zeros(12000)]
    a = _box_surface(rng, [0.3, 0.2, 0.0], [0.8, 0.6, 0.5])
    b = _box_surface(rng, [-1.2, -0.9, 0.0], [-0.9, -0.3, 0.9])
    p = np.r_[floor, a, b] + rng.normal(0, 0.001, (len(floor) + len(a) + len(b), 3))
    n = np.r_[np.tile([0, 0, 1.0], (len(floor), 1)), np.tile([1.0, 0, 0], (len(a) + len(b), 1))]
    return p, n


def _fused(p, n):
    return SimpleNamespace(points=p, normals=n, voxel=0.01, frames=np.full(len(p), 5))


SESSION = SimpleNamespace(camera=CameraModel(224, 172, 200.0, 200.0, 112.0, 86.0), tracking_frame="sim_world", name="t")
CAMS = make_T(np.tile(np.eye(3), (3, 1, 1)), np.array([[0, -2.5, 1.5], [2.5, 0, 1.5], [-2, 2, 1.6]]))


def _run(tmp_path, name, p, n, **ob):
    cfg = Config()
    for k, v in ob.items():
        setattr(cfg.obstacles, k, v)
    out = tmp_path / name
    out.mkdir()
    stage = run_obstacles(SESSION, _fused(p, n), CAMS, cfg)
    files = export_obstacles(stage, out, cfg)
    return stage, files, out


def test_robot_frame_exports_are_the_map_exports_moved_by_T_base_vr(tmp_path):
    from pipelines.export.octomap import occupied_cells
    from pipelines.export.voxels import load_binvox_cells

    rng = np.random.default_rng(21)
    p, n = _scene(rng)
    cal = tmp_path / "cal.json"
    cal.write_text(json.dumps({"T_base_vr": T_BASE_VR.tolist()}))
    s_map, f_map, out_map = _run(tmp_path, "map", p, n)
    s_rob, f_rob, out_rob = _run(tmp_path, "robot", p, n, calibration=str(cal))
    assert {"sdf", "json", "octomap", "voxels"} <= set(f_rob)
    j_map = json.loads((out_map / "obstacles.json").read_text())
    j_rob = json.loads((out_rob / "obstacles.json").read_text())
    assert j_rob["frame"] == "robot" and len(j_rob["boxes"]) == len(j_map["boxes"])
    for bm, br in zip(j_map["boxes"], j_rob["boxes"]):
        assert np.allclose(T_BASE_VR @ np.array(bm["T_world_box"]), np.array(br["T_world_box"]), atol=1e-9)
        assert np.allclose(bm["size"], br["size"])
    (pm,), (pr,) = j_map["planes"], j_rob["planes"]
    assert np.allclose(T_BASE_VR[:3, :3] @ pm["normal"], pr["normal"])
    x_base = transform_points(T_BASE_VR, -pm["offset"] * np.array(pm["normal"])[None])[0]
    assert abs(np.dot(pr["normal"], x_base) + pr["offset"]) < 1e-9
    # the box table is in the robot frame too
    assert np.allclose(s_rob.result.stats["box_list"][0]["centre"],
                       transform_points(T_BASE_VR, np.array([s_map.result.stats["box_list"][0]["centre"]]))[0], atol=1e-3)
    # occupancy: the same occupied cells in the .bt and the .binvox, those of the occupied points in the base frame
    res = s_rob.result
    r0 = Config().obstacles.occupancy_resolution
    want = np.unique(np.floor(transform_points(T_BASE_VR, p[res.occupied]) / r0).astype(np.int64), axis=0)
    got_bt = np.unique(occupied_cells(out_rob / "obstacles.bt"), axis=0)
    assert len(got_bt) == len(want) and (got_bt == want).all()
    centres, _, r = load_binvox_cells(out_rob / "obstacles.binvox")
    got_bv = np.unique(np.floor(centres / r + 1e-6).astype(np.int64), axis=0)
    assert np.isclose(r, r0) and (got_bv == want).all()


def test_octomap_has_free_space_between_the_cameras_and_the_surfaces(tmp_path):
    import octomap

    rng = np.random.default_rng(22)
    p, n = _scene(rng)
    _run(tmp_path, "m", p, n, occupancy_resolution=0.05)
    tree = octomap.OcTree(0.1)
    assert tree.readBinary(str(tmp_path / "m" / "obstacles.bt").encode())
    assert tree.getResolution() == pytest.approx(0.05)
    # the air between camera 1 and the face of box a it sees is free; the face is occupied; the
    # inside of the box was never seen (unknown)
    face = np.array([0.8, 0.4, 0.25])
    mid = tree.search(0.5 * (face + CAMS[1, :3, 3]))
    assert mid is not None and not tree.isNodeOccupied(mid)
    hit = tree.search(face + [0.01, 0, 0])
    assert hit is not None and tree.isNodeOccupied(hit)


def test_crop_keeps_only_the_workspace_and_an_empty_crop_is_an_error(tmp_path):
    rng = np.random.default_rng(23)
    p, n = _scene(rng)
    stage, _, _ = _run(tmp_path, "crop", p, n, crop=[0.0, 0.0, -0.1, 1.0, 1.0, 1.0])
    boxes = stage.result.scene.boxes
    assert boxes and all(b.center[0] > 0 for b in boxes)
    assert not any(b.contains(np.array([[-1.05, -0.6, 0.5]]))[0] for b in boxes)
    with pytest.raises(ScanmapError, match="crop box"):
        _run(tmp_path, "empty", p, n, crop=[5.0, 5.0, 5.0, 6.0, 6.0, 6.0])
    with pytest.raises(ScanmapError, match="empty"):
        _run(tmp_path, "degenerate", p, n, crop=[0.0, 0.0, 0.0, 1.0, -1.0, 1.0])


def test_bad_cell_files_are_one_line_errors(tmp_path):
    from pipelines.obstacles.cell import load_cell
    from pipelines.obstacles.robot import SHIPPED_ARM

    cfg = Config().obstacles
    bad = tmp_path / "cal.json"
    bad.write_text(json.dumps({"T_tool_tracker": np.eye(4).tolist()}))
    cfg.calibration = str(bad)
    with pytest.raises(ScanmapError, match="no T_base_vr"):
        load_cell(cfg)
    good = tmp_path / "good.json"
    good.write_text(json.dumps({"T_base_vr": T_BASE_VR.tolist()}))
    cfg.calibration = str(good)
    urdf = tmp_path / "bad.urdf"
    urdf.write_text("<robot name='x'><link name='a'><visual><geometry><box size='1 1'/>")
    joints = tmp_path / "j.csv"
    joints.write_text("j1,j2\n0,0\n")
    cfg.robot_urdf, cfg.robot_joints = str(urdf), str(joints)
    with pytest.raises(ScanmapError, match="does not parse"):
        load_cell(cfg)
    cfg.robot_urdf = str(SHIPPED_ARM)
    joints.write_text("shoulder_pan,j2\n0,0\n")
    with pytest.raises(ScanmapError, match="not joints of the robot"):
        load_cell(cfg)
    cfg.robot_joints = str(tmp_path / "missing.csv")
    with pytest.raises(ScanmapError, match="does not exist"):
        load_cell(cfg)


def _surface(scene, labels, spacing, rng):
    import trimesh

    keep = np.isin(scene.tri_label, labels)
    mesh = trimesh.Trimesh(scene.vertices, scene.triangles[keep], process=False)
    pts, _ = trimesh.sample.sample_surface(mesh, int(mesh.area / spacing ** 2), seed=int(rng.integers(1 << 30)))
    return pts


def test_the_robot_arm_is_carved_from_its_cell_and_no_box_enters_it(tmp_path):
    from devices.simulator.scenes import make_scene

    rng = np.random.default_rng(24)
    scene = make_scene(5, robot=True)
    arm = scene.robot
    robot = _surface(scene, [scene.robot_label], 0.008, rng)
    others = _surface(scene, [o.id for o in scene.obstacles if o.kind != "wall"], 0.015, rng)
    floor = np.c_[rng.uniform(-3, 3, (40000, 2)), np.zeros(40000)]
    p = np.r_[floor, others, robot]
    p += rng.normal(0, 0.002, p.shape)
    n = np.tile([0, 0, 1.0], (len(p), 1))
    cal = tmp_path / "cal.json"
    cal.write_text(json.dumps({"T_base_vr": np.linalg.inv(arm.T_world_base).tolist()}))
    joints = tmp_path / "joints.csv"
    joints.write_text(arm.joints_csv())
    stage, _, _ = _run(tmp_path, "arm", p, n, calibration=str(cal), frame="map", robot_urdf=arm.urdf,
                       robot_joints=str(joints), walls=False)
    res = stage.result
    is_robot = np.r_[np.zeros(len(floor) + len(others), bool), np.ones(len(robot), bool)]
    held = np.zeros(len(p), bool)
    for b in res.scene.boxes:
        held |= b.contains(p, 1e-6)
    assert 1 - held[is_robot].mean() >= 0.99 and stage.robot_points >= 0.99 * len(robot)
    assert held[~is_robot & (p[:, 2] > 0.05)].mean() > 0.99          # the other obstacles stay covered
    margin = Config().obstacles.robot_margin
    for part in arm.parts:   # the links shrunk by the margin: no box reaches in there
        if part.kind == "box":
            q = rng.uniform(-0.5, 0.5, (2000, 3)) * np.maximum(part.size - 2 * margin, 0)
        else:
            r = np.sqrt(rng.uniform(0, 1, 2000)) * max(part.radius - margin, 0)
            a = rng.uniform(0, 2 * np.pi, 2000)
            q = np.c_[r * np.cos(a), r * np.sin(a), rng.uniform(-0.5, 0.5, 2000) * max(part.length - 2 * margin, 0)]
        q = transform_points(part.T_world_part, q)
        assert not any(b.contains(q).any() for b in res.scene.boxes)


@pytest.mark.parametrize("opts, msg", [
    (["--calibration", "{cal}"], "no T_base_vr"),
    (["--crop", "0,0,0,1,1"], "six numbers"),
    (["--crop", "0,0,1,1,1,0"], "is empty"),
    (["--robot", "{urdf}", "--joints", "{joints}", "--calibration", "{good}"], "does not parse"),
    (["--frame", "robot"], "needs --calibration"),
])
def test_bad_cell_options_stop_the_command_before_anything_is_written(tmp_path, capsys, opts, msg):
    from scanmap.cli import main

    (tmp_path / "cal.json").write_text("{}")
    (tmp_path / "good.json").write_text(json.dumps({"T_base_vr": np.eye(4).tolist()}))
    (tmp_path / "bad.urdf").write_text("<robot><link")
    (tmp_path / "j.csv").write_text("j1\n0\n")
    names = {"cal": tmp_path / "cal.json", "good": tmp_path / "good.json", "urdf": tmp_path / "bad.urdf",
             "joints": tmp_path / "j.csv"}
    out = tmp_path / "out"
    rc = main(["reconstruct", str(tmp_path / "no-session"), "-o", str(out), "--quiet"] +
              [o.format(**names) for o in opts])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and msg in err and len(err.splitlines()) == 1, err
    assert not out.exists()


def test_facing_camera_is_the_camera_a_normal_faces_most_squarely():
    """The matrix-product form picks the camera of the direct (c, k, 3) formula, far from the origin too."""
    from pipelines.obstacles.stage import facing_camera

    rng = np.random.default_rng(3)
    p = rng.uniform(-3, 3, (3000, 3)) + [40.0, -25.0, 1.0]
    n = rng.normal(size=(3000, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    cams = rng.uniform(-2, 2, (150, 3)) + [40.0, -25.0, 1.5]
    d = cams[None] - p[:, None]
    r = np.linalg.norm(d, axis=2)
    direct = np.argmax(np.abs(np.einsum("ckj,cj->ck", d, n)) / r - 0.05 * r, axis=1)
    assert np.mean(facing_camera(p, n, cams, chunk=700) == direct) > 0.999
    assert np.array_equal(facing_camera(p, None, cams), np.argmin(r, axis=1))


def test_the_maps_frame_counts_reach_the_stage():
    """[obstacles] min_cluster_frames reads the frames that saw each map point (the fused map's
    `frames`): 1 (the default) keeps a surface seen by one frame, 2 leaves it out."""
    p, n = _scene(np.random.default_rng(9))
    frames = np.full(len(p), 5)
    lone = (p[:, 0] < -0.85) & (p[:, 2] > 0.01)                 # box b, seen by one frame
    frames[lone] = 1
    fused = SimpleNamespace(points=p, normals=n, voxel=0.01, frames=frames)
    for min_frames, held in ((1, True), (2, False)):
        cfg = Config()
        cfg.obstacles.min_cluster_frames = min_frames
        scene = run_obstacles(SESSION, fused, CAMS, cfg).result.scene
        inside = np.zeros(lone.sum(), bool)
        for b in scene.boxes:
            inside |= b.contains(p[lone], tolerance=0.005)
        assert inside.mean() > 0.99 if held else inside.mean() < 0.01, (min_frames, inside.mean())
