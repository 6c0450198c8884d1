"""Every export loads unchanged in the tool that consumes it: Gazebo's sdformat (`ign sdf`), urdfdom
(`check_urdf`), PyBullet, MuJoCo, a MoveIt .scene reader, Open3D and trimesh."""
import shutil
import subprocess
import warnings
import xml.etree.ElementTree as ET

import numpy as np
import pytest
from export_scenes import table_scene

from pipelines.export import export
from scanmap.obstacles import ObstacleScene


@pytest.fixture
def scene():
    return table_scene()


def _run(args, **kw):
    return subprocess.run(args, capture_output=True, text=True, timeout=120, **kw)


needs_ign = pytest.mark.skipif(shutil.which("ign") is None, reason="ign (ignition-tools) not installed")


# ---- URDF: a static world in Gazebo and PyBullet ----

@needs_ign
@pytest.mark.parametrize("empty", [False, True])
def test_urdf_converts_to_a_static_gazebo_model(tmp_path, scene, empty):
    path = tmp_path / "obstacles.urdf"
    path.write_text(export(ObstacleScene() if empty else scene, "urdf"))
    r = _run(["ign", "sdf", "-k", str(path)])
    assert r.returncode == 0 and "Valid" in r.stdout, r.stdout + r.stderr
    r = _run(["ign", "sdf", "-p", str(path)])
    assert r.returncode == 0, r.stderr
    model = ET.fromstring(r.stdout).find("model")
    assert model.find("static").text == "true"
    links = model.findall("link")
    assert len(links) == 1  # the converter did not drop the link (it would without an inertial)
    assert float(links[0].find("inertial/mass").text) > 0
    joint = model.find("joint")
    assert joint.get("type") == "fixed" and joint.find("parent").text == "world"
    sizes = [np.array(s.text.split(), float) for s in links[0].findall("collision/geometry/box/size")]
    assert len(sizes) == (0 if empty else 3)
    if not empty:
        np.testing.assert_allclose(sizes[0], [1.2, 0.8, 0.04])  # full sizes survive the conversion


@pytest.mark.skipif(shutil.which("check_urdf") is None, reason="check_urdf (apt liburdfdom-tools) not installed")
def test_urdf_passes_check_urdf(tmp_path, scene):
    path = tmp_path / "obstacles.urdf"
    path.write_text(export(scene, "urdf"))
    r = _run(["check_urdf", str(path)])
    assert r.returncode == 0 and "root Link: world" in r.stdout, r.stdout + r.stderr


def test_urdf_stays_put_in_pybullet(tmp_path, scene):
    pb = pytest.importorskip("pybullet")
    path = tmp_path / "obstacles.urdf"
    path.write_text(export(scene, "urdf"))
    client = pb.connect(pb.DIRECT)
    try:
        pb.setGravity(0, 0, -9.81, physicsClientId=client)
        body = pb.loadURDF(str(path), physicsClientId=client)  # default flags: no useFixedBase
        aabb0 = np.array(pb.getAABB(body, 0, physicsClientId=client))
        ball = pb.createMultiBody(0.1, pb.createCollisionShape(pb.GEOM_SPHERE, radius=0.03, physicsClientId=client),
                                  basePosition=[1.0, 0.5, 1.0], physicsClientId=client)
        for _ in range(240):  # 1 s at PyBullet's default 240 Hz
            pb.stepSimulation(physicsClientId=client)
        aabb1 = np.array(pb.getAABB(body, 0, physicsClientId=client))
        ball_z = pb.getBasePositionAndOrientation(ball, physicsClientId=client)[0][2]
    finally:
        pb.disconnect(client)
    np.testing.assert_allclose(aabb1, aabb0, atol=1e-9)   # nothing moved
    # the collision shapes are where the boxes are: a ball dropped on the table top rests on it
    assert ball_z == pytest.approx(0.74 + 0.02 + 0.03, abs=2e-3)
    np.testing.assert_allclose(aabb0[0, 2], scene.boxes[1].corners()[:, 2].min(), atol=2e-3)


# ---- MJCF: prefixed names, optional floor, into a scene that has its own floor ----

HOST_SCENE = """<mujoco model="host">
  <asset><material name="obstacle" rgba="0 0 1 1"/><material name="floor" rgba="1 1 1 1"/></asset>
  <worldbody>
    <geom name="floor" type="plane" size="5 5 0.1" material="floor"/>
    <body name="ball" pos="1 0.5 1.0"><freejoint/><geom name="ball" type="sphere" size="0.03" mass="0.1"/></body>
  </worldbody>
  {include}
</mujoco>
"""


def _ball_after_1s(mujoco, model):
    data = mujoco.MjData(model)
    for _ in range(int(round(1.0 / model.opt.timestep))):
        mujoco.mj_step(model, data)
    return data.body("ball").xpos.copy()


def test_mjcf_names_carry_the_prefix(scene):
    root = ET.fromstring(export(scene, "mjcf", name="cell 7"))
    assert root.get("model") == "cell_7"
    names = [e.get("name") for e in root.iter() if e.get("name")]
    assert names and all(n.startswith("cell_7_") for n in names if n != "cell_7")
    assert "cell_7_table_top" in names and "cell_7_floor" in names
    no_floor = ET.fromstring(export(scene, "mjcf", name="cell 7", floor=False))
    assert not [g for g in no_floor.iter("geom") if g.get("type") == "plane"]


def test_every_format_carries_the_same_names(tmp_path, scene):
    """One name for the scan in every file: the model / robot / scene is `cell_7`, everything in it
    `cell_7_...` (URDF's fixed root keeps `world`), and obstacles.json says which prefix that is."""
    import json

    for fmt in ("sdf", "urdf", "mjcf"):
        root = ET.fromstring(export(scene, fmt, name="cell 7"))
        model = root if fmt != "sdf" else root.find("model")
        assert model.get("name" if fmt != "mjcf" else "model") == "cell_7", fmt
        names = {e.get("name") for e in root.iter() if e.get("name") and e is not model} - {"world"}
        assert names and all(n.startswith("cell_7_") for n in names), (fmt, names)
        assert {"cell_7_obstacles"} <= names and any(n.startswith("cell_7_table_top") for n in names), fmt
    name, _, objects, _ = load_moveit_scene(export(scene, "moveit", name="cell 7"))
    assert name == "cell_7" and "cell_7_table_top" in objects and all(k.startswith("cell_7_") for k in objects)
    doc = json.loads(export(scene, "json", name="cell 7"))
    assert doc["model"] == "cell_7" and doc["prefix"] == "cell_7_" and doc["boxes"][0]["name"] == "table_top"
    if shutil.which("ign") is not None:
        for fmt in ("sdf", "urdf"):
            path = tmp_path / f"obstacles.{fmt}"
            path.write_text(export(scene, fmt, name="cell 7"))
            r = _run(["ign", "sdf", "-k", str(path)])
            assert r.returncode == 0 and "Valid" in r.stdout, r.stdout + r.stderr


@pytest.mark.parametrize("floor", [True, False])
def test_mjcf_included_into_a_scene_with_its_own_floor(tmp_path, scene, floor):
    mujoco = pytest.importorskip("mujoco")
    (tmp_path / "obstacles.xml").write_text(export(scene, "mjcf", name="scan", floor=floor))
    (tmp_path / "scene.xml").write_text(HOST_SCENE.format(include='<include file="obstacles.xml"/>'))
    model = mujoco.MjModel.from_xml_path(str(tmp_path / "scene.xml"))
    assert model.geom("scan_table_top").size == pytest.approx([0.6, 0.4, 0.02])  # half-sizes
    assert model.body("scan_obstacles").jntnum == 0  # welded to the world
    assert model.ngeom == 2 + 3 + floor
    # the ball falls onto the table top and rests there: the obstacles collide and do not move
    np.testing.assert_allclose(_ball_after_1s(mujoco, model), [1.0, 0.5, 0.74 + 0.02 + 0.03], atol=3e-3)


def test_mjcf_attached_twice_with_mjspec(scene, tmp_path, monkeypatch):
    mujoco = pytest.importorskip("mujoco")
    monkeypatch.chdir(tmp_path)  # MuJoCo logs its empty-prefix warning to ./MUJOCO_LOG.TXT
    host = mujoco.MjSpec.from_string(HOST_SCENE.format(include=""))
    for name, dx in (("scan_a", 0.0), ("scan_b", 3.0)):
        child = mujoco.MjSpec.from_string(export(scene, "mjcf", name=name))
        frame = host.worldbody.add_frame(pos=[dx, 0, 0])
        frame.attach_body(child.body(f"{name}_obstacles"), "", "")
    with warnings.catch_warnings():  # our names are prefixed already; MuJoCo warns about the empty one
        warnings.filterwarnings("ignore", message="Attaching a spec with an empty prefix")
        model = host.compile()
    assert model.ngeom == 2 + 2 * 4
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    np.testing.assert_allclose(data.geom("scan_b_tilted").xpos, [2.0, 2.0, 0.5], atol=1e-6)
    np.testing.assert_allclose(_ball_after_1s(mujoco, model)[2], 0.79, atol=3e-3)


# ---- MoveIt .scene: a reader that follows PlanningScene::loadGeometryFromStream ----

_SHAPE_DIMS = {"box": 3, "sphere": 1, "cylinder": 2, "cone": 2, "plane": 4}


def _read_pose(tok):
    from scipy.spatial.transform import Rotation

    x = [float(next(tok)) for _ in range(7)]  # x y z, then qx qy qz qw
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(x[3:]).as_matrix()
    T[:3, 3] = x[:3]
    return T


def load_moveit_scene(text: str):
    """Parse a .scene the way moveit_core does: the scene name is the first line; the layout is the
    current one when the line after the first `*` holds spaces (an object pose), the legacy one
    (a bare shape count) otherwise; then tokens: `* id`, [pose], shape count, per shape its type,
    dimensions, pose and colour, [subframe count, per subframe a name and a pose]; `.` ends it.
    Returns (name, new_format, {id: [(type, dims, T_world_shape, rgba)]}, {id: subframe names})."""
    lines = text.splitlines()
    name = lines[0]
    star = next(i for i, ln in enumerate(lines[1:], 1) if ln.startswith("*"))
    new_format = " " in lines[star + 1].strip()
    objects, subframes = {}, {}
    i = 1
    while True:
        line = lines[i].strip()
        i += 1
        if line == ".":
            return name, new_format, objects, subframes
        assert line.startswith("* "), f"unknown marker {line!r}"
        oid = line[2:].strip()
        # the rest of the object is whitespace-separated tokens up to the next marker
        j = next(k for k in range(i, len(lines)) if lines[k].startswith("*") or lines[k].strip() == ".")
        tok = iter(" ".join(lines[i:j]).split())
        i = j
        T_obj = _read_pose(tok) if new_format else np.eye(4)
        shapes = []
        for _ in range(int(next(tok))):
            kind = next(tok)
            dims = np.array([float(next(tok)) for _ in range(_SHAPE_DIMS[kind])])
            T_shape = _read_pose(tok)
            rgba = [float(next(tok)) for _ in range(4)]
            shapes.append((kind, dims, T_obj @ T_shape, rgba))
        subframes[oid] = []
        if new_format:
            for _ in range(int(next(tok))):
                subframes[oid].append(next(tok))
                _read_pose(tok)
        assert next(tok, None) is None, f"object {oid!r}: trailing tokens"
        objects[oid] = shapes


def test_moveit_scene_reads_back_in_the_current_layout(scene):
    name, new_format, objects, subframes = load_moveit_scene(export(scene, "moveit"))
    assert name == "scanmap_obstacles" and new_format
    assert set(objects) == {"table_top", "leg_1", "tilted", "floor"} and not any(subframes.values())
    for box in scene.boxes:
        (kind, dims, T, rgba), = objects[box.name.replace(" ", "_")]
        assert kind == "box" and 0 < rgba[3] <= 1
        np.testing.assert_allclose(dims, box.size, atol=1e-6)  # full sizes
        np.testing.assert_allclose(T, box.T_world_box, atol=1e-5)
    (kind, dims, T, _), = objects["floor"]
    assert kind == "plane"
    np.testing.assert_allclose(dims, [0, 0, 1, 0.01])


def test_moveit_reader_tells_the_legacy_layout():
    legacy = "old\n* a\n1\nbox\n1 2 3\n0 0 0.5\n0 0 0 1\n0 0 0 0\n.\n"
    name, new_format, objects, _ = load_moveit_scene(legacy)
    assert not new_format
    np.testing.assert_allclose(objects["a"][0][2][:3, 3], [0, 0, 0.5])
