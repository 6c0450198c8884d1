"""Scene families of the simulator: classic unchanged, clutter drawn as documented, parts valid, a small
clutter scan reconstructs and evaluates. Fixed seeds (never drawn in the test)."""
import hashlib
import json

import numpy as np
import pytest

from devices.simulator.path import make_path
from devices.simulator.scene import part_mesh
from devices.simulator.scenes import make_scene, scene_family
from devices.simulator.scene_clutter import AGAINST_WALL, CENTRAL
from scanmap.errors import ScanmapError

CLUTTER_SEEDS = range(40, 64)


def _digest(sc) -> str:
    """The classic scene's arrays (rounded to 1e-9 m so a last-bit change of a library does not count)."""
    h = hashlib.sha256()
    for a in (np.round(sc.vertices, 9), sc.triangles, sc.tri_label, np.round(sc.texture.base, 9),
              np.round(sc.texture.stripe_k, 9)):
        h.update(np.ascontiguousarray(a).tobytes())
    h.update(json.dumps([[o.id, o.name, o.kind, [p.kind for p in o.parts]] for o in sc.obstacles]).encode())
    h.update(np.round(np.r_[sc.half_extent, sc.obstacle_radius], 9).tobytes())
    return h.hexdigest()[:16]


@pytest.mark.parametrize("seed, kw, digest", [
    (0, {}, "d40d532c3588064f"), (3, {}, "9fc45b5c1d078710"), (11, {"robot": True}, "091d7790223e248a"),
    (5, {"n_obstacles": 8}, "9a4ebd13586096a9")])
def test_classic_scene_is_what_it_was_before_the_families(seed, kw, digest):
    # digests computed with main c72bb96's scene.py, before the families existed
    assert _digest(make_scene(seed, **kw)) == digest
    assert _digest(make_scene(seed, family="classic", **kw)) == digest
    assert make_scene(seed).family == "classic" and make_scene(seed).fence is None


def test_mixed_draws_the_family_per_seed():
    fams = {s: scene_family(s, "mixed") for s in range(40)}
    assert 10 <= sum(f == "clutter" for f in fams.values()) <= 30
    for s in (0, 1, 2, 3):
        a, b = make_scene(s, family="mixed"), make_scene(s, family=fams[s])
        assert a.family == fams[s] and np.array_equal(a.vertices, b.vertices)
    with pytest.raises(ScanmapError, match="scene family"):
        make_scene(0, family="forest")


def _vertices(part):
    return part_mesh(part)[0]


def test_clutter_is_drawn_as_documented():
    kinds, n_groups, extents = set(), [], []
    tilted_cyl = tilted_box = missing = off_square = against = 0
    for s in CLUTTER_SEEDS:
        sc = make_scene(s, family="clutter")
        assert sc.family == "clutter"
        inner = [o for o in sc.obstacles if o.kind != "wall"]
        kinds |= {o.kind for o in inner}
        n_groups.append(len(inner))
        n = sc.fence[:, :2]
        missing += int(sc.fence[:, 3].sum() == 3)
        turn = np.degrees(np.arccos(np.abs(np.einsum("ij,ij->i", n, np.roll(n, -1, axis=0)))))
        off_square += int(np.any(np.abs(turn - 90) > 4))
        for o in inner:
            for p in o.parts:
                axis_z = abs(p.T_world_part[2, 2])
                tilted_cyl += int(p.kind == "cylinder" and axis_z < 0.99)
                tilted_box += int(p.kind == "box" and axis_z < 0.99)
                v = _vertices(p)
                extents.append(np.ptp(v, axis=0).max())
            v = np.vstack([_vertices(p) for p in o.parts])
            gap = sc.fence[:, 2] - (v[:, :2] @ n.T).max(axis=0)
            against += int(np.any((gap < 0.04) & (sc.fence[:, 3] > 0)))
    assert kinds >= set(CENTRAL) | set(AGAINST_WALL) | {"monitor", "keyboard"}
    assert min(n_groups) >= 3 and max(n_groups) >= 15          # desks bring their monitors, keyboards, items
    assert min(extents) < 0.08 and max(extents) > 1.7           # 5 cm .. 2 m
    assert tilted_cyl >= 10 and tilted_box >= 5 and against >= 10
    assert 2 <= missing <= 16 and off_square >= 5


def test_clutter_group_count_is_checked():
    assert len([o for o in make_scene(1, 3, family="clutter").obstacles if o.kind != "wall"]) >= 3
    for bad in (2, 16):
        with pytest.raises(ScanmapError, match="3..15"):
            make_scene(1, bad, family="clutter")


@pytest.mark.parametrize("seed", list(CLUTTER_SEEDS)[:8])
def test_clutter_parts_are_valid_inside_the_fence_and_clear_of_the_path(seed):
    import open3d as o3d

    sc = make_scene(seed, family="clutter")
    assert set(np.unique(sc.tri_label)) == {0} | {o.id for o in sc.obstacles}
    for o in sc.obstacles:
        for p in o.parts:
            T = p.T_world_part
            R = T[:3, :3]
            assert np.all(np.isfinite(T)) and np.allclose(R @ R.T, np.eye(3), atol=1e-9)
            assert np.isclose(np.linalg.det(R), 1)
            dims = p.size if p.kind == "box" else np.array([p.radius, p.length])
            assert np.all(np.isfinite(dims)) and np.all(dims > 0) and p.volume > 0
            if o.kind == "wall":
                continue
            v = _vertices(p)
            assert v[:, 2].min() > -1e-9                        # on or above the floor
            assert np.all(v[:, :2] @ sc.fence[:, :2].T <= sc.fence[:, 2] + 1e-9)   # inside every wall line
    # the whole camera loop keeps clear of every obstacle surface (walls included)
    path = make_path(seed, sc.obstacle_radius, sc.half_extent, 0.0, 60.0)
    loop = path._loop(np.linspace(0, 2 * np.pi, 1500))
    d = sc.obstacle_raycasting_scene().compute_distance(o3d.core.Tensor(loop.astype(np.float32))).numpy()
    assert d.min() > 0.35


def test_clutter_with_a_robot():
    sc = make_scene(7, robot=True, family="clutter")
    assert sc.robot is not None and sc.robot_label == len(sc.obstacles) + 1
    assert np.any(sc.tri_label == sc.robot_label)


def test_small_clutter_scan_reconstructs_and_evaluates(tmp_path):
    pytest.importorskip("open3d")
    from scanmap.cli import main

    out = tmp_path / "c"
    assert main(["simulate", str(out), "--scene", "clutter", "--seed", "41", "--frames", "6", "--faults", "none",
                 "--quiet"]) == 0
    truth = json.loads((out / "truth" / "truth.json").read_text())
    assert truth["settings"]["scene"] == "clutter" and truth["cell"]["scene"] == "clutter"
    assert len(truth["cell"]["fence"]) == 4
    cfg = tmp_path / "fast.toml"
    cfg.write_text("[reconstruct]\nstitching = false\nreport = false\n")
    assert main(["reconstruct", str(out / "session"), "-o", str(out / "res"), "--config", str(cfg), "--quiet"]) == 0
    assert main(["evaluate", str(out / "res"), "--truth", str(out / "truth"), "--json", str(tmp_path / "ev.json"),
                 "--no-baseline"]) == 0
    ev = json.loads((tmp_path / "ev.json").read_text())["result"]
    assert ev["poses"]["frames_total"] == 6 and ev["map"]["map_points"] > 1000
    assert 0 < ev["obstacles"]["obstacle_coverage"] <= 1 and np.isfinite(ev["obstacles"]["excess_volume_m3"])


def test_scene_family_from_the_config(tmp_path):
    from scanmap.config import load_config

    cfg_file = tmp_path / "sim.toml"
    cfg_file.write_text('[simulator]\nscene = "mixed"\n')
    assert load_config(str(cfg_file)).simulator.scene == "mixed"
    assert load_config(None).simulator.scene == "classic"
    cfg_file.write_text('[simulator]\nscene = "forest"\n')
    with pytest.raises(ScanmapError):
        load_config(str(cfg_file))


@pytest.mark.parametrize("seed", [40, 44, 47])
def test_clutter_calibration_motion_keeps_clear(seed):
    import open3d as o3d

    from devices.simulator.scan import make_rig
    from scanmap.config import SimulatorConfig

    rig = make_rig(SimulatorConfig(seed=seed, frames=50, scene="clutter", motion="calibration", faults="none"))
    p = rig.path.positions(np.linspace(0.0, 12.0, 300))
    d = rig.scene.obstacle_raycasting_scene().compute_distance(o3d.core.Tensor(p.astype(np.float32))).numpy()
    assert d.min() > 0.5
