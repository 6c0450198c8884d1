import numpy as np
import pytest

from devices.simulator.path import make_path
from devices.simulator.scene import reflectivity
from devices.simulator.scenes import make_scene
from scanmap.errors import ScanmapError


@pytest.mark.parametrize("seed", [0, 1, 7])
def test_scene_has_the_cell_contents(seed):
    sc = make_scene(seed)
    kinds = [o.kind for o in sc.obstacles]
    assert kinds.count("wall") == 4
    inner = [o for o in sc.obstacles if o.kind != "wall"]
    assert 4 <= len(inner) <= 8
    assert kinds.count("table") == 1 and kinds.count("pedestal") == 1
    table = next(o for o in sc.obstacles if o.kind == "table")
    assert len(table.parts) == 5                       # a top and four legs
    assert next(o for o in sc.obstacles if o.kind == "pedestal").parts[0].kind == "cylinder"
    # every obstacle stands on the floor and lies inside the fence
    for o in inner:
        zmin = min(p.T_world_part[2, 3] - (p.size[2] if p.kind == "box" else p.length) / 2 for p in o.parts)
        assert abs(zmin) < 1e-9
        c = o.parts[0].T_world_part[:2, 3]
        assert abs(c[0]) < sc.half_extent[0] - 1 and abs(c[1]) < sc.half_extent[1] - 1
    # labels: floor 0 and one id per obstacle
    assert set(np.unique(sc.tri_label)) == {0} | {o.id for o in sc.obstacles}


def test_scene_is_random_per_seed_and_reproducible():
    a, b, c = make_scene(3), make_scene(3), make_scene(4)
    assert np.array_equal(a.vertices, b.vertices)
    assert a.vertices.shape != c.vertices.shape or not np.allclose(a.vertices, c.vertices)


def test_box_yaws_vary():
    yaws = []
    for seed in range(4):
        for o in make_scene(seed).obstacles:
            if o.kind == "box":
                R = o.parts[0].T_world_part[:3, :3]
                yaws.append(np.arctan2(R[1, 0], R[0, 0]))
    assert np.std(yaws) > 0.5


def test_obstacle_count_is_checked():
    with pytest.raises(ScanmapError, match="4..8"):
        make_scene(0, n_obstacles=12)


def test_reflectivity_is_a_function_of_world_position():
    sc = make_scene(2)
    rng = np.random.default_rng(0)
    p = rng.uniform(-2, 2, (5000, 3))
    lab = rng.integers(0, len(sc.obstacles) + 1, 5000)
    r1 = reflectivity(sc.texture, p, lab)
    r2 = reflectivity(sc.texture, p[::-1].copy(), lab[::-1].copy())[::-1]
    assert np.array_equal(r1, r2)                 # independent of order / batch: stable across views
    assert r1.min() >= 0.05 and r1.max() <= 0.95
    # texture at several scales along a 2 m line on the floor
    x = np.linspace(0, 2, 4000)
    line = np.c_[x, np.zeros_like(x), np.zeros_like(x)]
    r = reflectivity(sc.texture, line, np.zeros(len(x), int))
    fine = np.abs(np.diff(r[::2])).mean()           # 1 mm steps: speckle
    coarse = r.reshape(20, -1).mean(axis=1).std()   # 10 cm means: blobs
    assert fine > 1e-3 and coarse > 0.02


def test_path_speed_smoothness_and_view():
    sc = make_scene(5)
    path = make_path(5, sc.obstacle_radius, sc.half_extent, 0.0, 20.0)
    t = np.arange(0.5, 19.5, 1 / 250)
    T = path.poses(t)
    R = T[:, :3, :3]
    assert np.allclose(R @ np.swapaxes(R, 1, 2), np.eye(3), atol=1e-9)
    v = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1) * 250
    assert 0.18 <= v.min() and v.max() <= 0.52
    acc = np.abs(np.diff(v)) * 250
    assert acc.max() < 1.0                          # smooth: no kinks
    # inside the fence, 1 m or more from every obstacle centre line, looking into the cell
    p = T[:, :3, 3]
    assert np.all(np.abs(p[:, 0]) < sc.half_extent[0] - 0.4) and np.all(np.abs(p[:, 1]) < sc.half_extent[1] - 0.4)
    r_xy = np.hypot(p[:, 0], p[:, 1])
    assert r_xy.min() > sc.obstacle_radius + 0.9
    z_axis = R[:, :, 2]
    to_centre = -p / np.linalg.norm(p, axis=1, keepdims=True)
    assert np.all(np.einsum("ij,ij->i", z_axis, to_centre) > 0.5)
    # 5 Hz frames overlap strongly
    Tf = path.poses(np.arange(0.5, 19.5, 0.2))
    step = np.linalg.norm(np.diff(Tf[:, :3, 3], axis=0), axis=1)
    rel = np.swapaxes(Tf[:-1, :3, :3], 1, 2) @ Tf[1:, :3, :3]
    ang = np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert step.max() < 0.11 and ang.max() < 6.0        # >= 85 % of a 40 deg view shared


def test_static_path_does_not_move():
    sc = make_scene(1)
    path = make_path(1, sc.obstacle_radius, sc.half_extent, 0.0, 10.0, static=True)
    T = path.poses(np.linspace(0, 10, 50))
    assert np.allclose(T, T[0])
