"""Exporters: SDF validates with `ign sdf -k`, MJCF loads in MuJoCo with half-sizes, all formats agree."""
import json
import shutil
import subprocess
import xml.etree.ElementTree as ET

import numpy as np
import pytest
from export_scenes import table_scene
from scipy.spatial.transform import Rotation

from pipelines.export import EXPORTERS, FILENAMES, export, write_exports
from scanmap.errors import ScanmapError
from scanmap.obstacles import ObstacleScene


@pytest.fixture
def scene():
    return table_scene()


def _ign():
    return shutil.which("ign")


@pytest.mark.skipif(_ign() is None, reason="ign (ignition-tools) not installed")
def test_sdf_validates_with_ign(tmp_path, scene):
    path = tmp_path / "obstacles.sdf"
    path.write_text(export(scene, "sdf"))
    r = subprocess.run([_ign(), "sdf", "-k", str(path)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr


@pytest.mark.skipif(_ign() is None, reason="ign (ignition-tools) not installed")
def test_sdf_validator_rejects_broken_file(tmp_path, scene):
    # guards the test above against a validator that accepts anything
    path = tmp_path / "bad.sdf"
    path.write_text(export(scene, "sdf").replace("<size>", "<size>x", 1))
    r = subprocess.run([_ign(), "sdf", "-k", str(path)], capture_output=True, text=True, timeout=60)
    assert r.returncode != 0


def test_sdf_content_matches_boxes(scene):
    root = ET.fromstring(export(scene, "sdf"))
    assert root.get("version") == "1.9"
    model = root.find("model")
    assert model.find("static").text == "true"
    cols = model.findall("link/collision")
    vis = model.findall("link/visual")
    assert len(cols) == len(vis) == 4  # 3 boxes + floor plane
    sizes = [np.array(c.find("geometry/box/size").text.split(), float) for c in cols if c.find("geometry/box") is not None]
    np.testing.assert_allclose(sizes[0], [1.2, 0.8, 0.04])  # full sizes
    pose = np.array(cols[2].find("pose").text.split(), float)
    np.testing.assert_allclose(pose[:3], [-1.0, 2.0, 0.5], atol=1e-6)
    R = Rotation.from_euler("xyz", pose[3:]).as_matrix()
    np.testing.assert_allclose(R, scene.boxes[2].T_world_box[:3, :3], atol=1e-5)
    names = [c.get("name") for c in cols]
    assert len(set(names)) == len(names) and all(" " not in n for n in names)


def test_mjcf_loads_in_mujoco_with_half_sizes(scene):
    mujoco = pytest.importorskip("mujoco")
    model = mujoco.MjModel.from_xml_string(export(scene, "mjcf"))
    assert model.ngeom == 4
    box_ids = [i for i in range(model.ngeom) if model.geom_type[i] == mujoco.mjtGeom.mjGEOM_BOX]
    np.testing.assert_allclose(model.geom_size[box_ids[0]], [0.6, 0.4, 0.02], atol=1e-9)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    np.testing.assert_allclose(data.geom_xpos[box_ids[2]], [-1.0, 2.0, 0.5], atol=1e-6)
    np.testing.assert_allclose(data.geom_xmat[box_ids[2]].reshape(3, 3), scene.boxes[2].T_world_box[:3, :3], atol=1e-5)
    plane = [i for i in range(model.ngeom) if model.geom_type[i] == mujoco.mjtGeom.mjGEOM_PLANE][0]
    np.testing.assert_allclose(data.geom_xpos[plane], [0, 0, -0.01], atol=1e-9)


def test_urdf_parses_with_full_sizes(scene):
    root = ET.fromstring(export(scene, "urdf"))
    boxes = root.findall("link/collision/geometry/box")
    assert len(boxes) == 3
    np.testing.assert_allclose(np.array(boxes[1].get("size").split(), float), [0.05, 0.05, 0.72])
    origin = root.findall("link/collision/origin")[2]
    np.testing.assert_allclose(np.array(origin.get("xyz").split(), float), [-1.0, 2.0, 0.5])
    trimesh = pytest.importorskip("trimesh")  # noqa: F841  (URDF has no loader in trimesh; parse is enough)


def test_json_round_trip(scene):
    d = json.loads(export(scene, "json"))
    back = ObstacleScene.from_dict(d)
    assert len(back.boxes) == 3
    np.testing.assert_allclose(back.boxes[2].T_world_box, scene.boxes[2].T_world_box)


@pytest.mark.parametrize("size", [[0.0, 1.0, 1.0], [-0.1, 1.0, 1.0], [np.nan, 1.0, 1.0]])
def test_bad_sizes_refused_everywhere(tmp_path, scene, size):
    scene.boxes[0].size = np.array(size)
    for fmt in EXPORTERS:
        with pytest.raises(ScanmapError):
            export(scene, fmt)
    with pytest.raises(ScanmapError):
        write_exports(scene, tmp_path / "out")
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


def test_write_exports_writes_every_format(tmp_path, scene):
    paths = write_exports(scene, tmp_path)
    assert set(paths) == set(EXPORTERS)
    for fmt, p in paths.items():
        assert p.name == FILENAMES[fmt] and p.stat().st_size > 0
    with pytest.raises(ScanmapError, match="nope"):
        export(scene, "nope")


def test_empty_scene_exports(tmp_path):
    empty = ObstacleScene(boxes=[], planes=[], cylinders=[], spheres=[])
    for fmt in EXPORTERS:
        assert export(empty, fmt)
    mujoco = pytest.importorskip("mujoco")
    mujoco.MjModel.from_xml_string(export(empty, "mjcf"))


def test_name_option_reaches_the_mjcf_config():
    import argparse

    from scanmap.commands.reconstruct import _overrides, add_arguments
    from scanmap.config import load_config

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    cfg = load_config(None, _overrides(parser.parse_args(["s", "-o", "o", "--name", "cell 7"])))
    assert cfg.reconstruct.export_name == "cell 7" and cfg.reconstruct.export_floor
    assert 'model="cell_7"' in export(table_scene(), "mjcf", name=cfg.reconstruct.export_name)
