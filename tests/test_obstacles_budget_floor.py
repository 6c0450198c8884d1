"""The box budget (every occupied point held, at most max_boxes) and the floor found as the floor."""
import logging

import numpy as np

from pipelines.obstacles import MapInput, find_obstacles
from pipelines.obstacles.budget import covered
from scanmap.config import ObstaclesConfig
from test_reconstruct_obstacles import _box_surface


def _plane(rng, n, lo, hi, z_of_xy, normal):
    xy = rng.uniform(lo, hi, (n, 2))
    p = np.c_[xy, z_of_xy(xy)]
    return p, np.tile(normal, (n, 1))


def _office(rng, tilt_deg=3.0, floor=True):
    """A floor tilted by tilt_deg about x, a desk whose top is larger than the floor seen, a wall."""
    t = np.tan(np.radians(tilt_deg))
    n_floor = np.array([0.0, -t, 1.0]) / np.hypot(1, t)
    parts = []
    if floor:
        parts.append(_plane(rng, 15000, [-1.5, -1.5], [1.5, 1.5], lambda xy: xy[:, 1] * t, n_floor))
    top = _plane(rng, 40000, [-0.8, -0.4], [0.8, 0.4], lambda xy: 0.75 + xy[:, 1] * t, n_floor)
    parts.append(top)
    for cx in (-0.75, 0.75):     # the desk's legs, below its top
        leg = _box_surface(rng, [cx - 0.03, -0.03, 0.0], [cx + 0.03, 0.03, 0.73], spacing=0.005, top=False)
        parts.append((leg, np.tile([1.0, 0, 0], (len(leg), 1))))
    wall = np.c_[np.full(20000, -1.5), rng.uniform(-1.5, 1.5, 20000), rng.uniform(0, 2.0, 20000)]
    parts.append((wall, np.tile([1.0, 0, 0], (len(wall), 1))))
    p = np.concatenate([a for a, _ in parts])
    n = np.concatenate([b for _, b in parts])
    return p + rng.normal(0, 0.002, p.shape), n, n_floor


def test_the_floor_is_the_tilted_floor_not_the_larger_desk_top(caplog):
    rng = np.random.default_rng(11)
    p, n, n_floor = _office(rng)
    hint = np.array([0.0, np.sin(np.radians(42)), np.cos(np.radians(42))])   # a hand-turned camera's mean up
    with caplog.at_level(logging.WARNING, logger="scanmap"):
        res = find_obstacles(MapInput(p, 0.01, normals=n, up=np.array([0, 0, 1.0]), up_hint=hint),
                             ObstaclesConfig(walls=False))
    floor = res.scene.planes[0]
    assert np.degrees(np.arccos(floor.normal @ n_floor)) < 0.5
    assert abs(floor.offset) < 0.005
    assert not [r for r in caplog.records if "floor" in r.getMessage()]
    # the floor frame (--frame floor): z up from the floor, origin on it
    from scanmap.geometry import invert
    from scanmap.obstacles import transform_scene

    in_floor = transform_scene(res.scene, invert(res.T_world_floor), "floor")
    assert np.allclose(in_floor.planes[0].normal, [0, 0, 1], atol=1e-9) and abs(in_floor.planes[0].offset) < 1e-9


def test_no_floor_in_view_is_a_warning_not_the_desk_top(caplog):
    rng = np.random.default_rng(12)
    p, n, _ = _office(rng, floor=False)
    with caplog.at_level(logging.WARNING, logger="scanmap"):
        res = find_obstacles(MapInput(p, 0.01, normals=n, up=np.array([0, 0, 1.0])), ObstaclesConfig(walls=False))
    assert res.scene.planes == [] and not res.stats["floor_found"]
    assert any("no floor" in r.getMessage() for r in caplog.records)
    # the desk top is an obstacle, not the floor
    top = np.array([[0.0, 0.0, 0.75], [0.5, 0.2, 0.76]])
    assert any(b.contains(top, 0.01).all() for b in res.scene.boxes)


def test_many_objects_fit_the_budget_and_every_point_stays_covered():
    rng = np.random.default_rng(13)
    floor = np.c_[rng.uniform(-3, 3, (60000, 2)), np.zeros(60000)]
    objs = []
    for _ in range(120):   # clutter: 120 small objects, more than the budget
        c = rng.uniform(-2.7, 2.7, 2)
        s = rng.uniform(0.05, 0.25, 3)
        objs.append(_box_surface(rng, [c[0], c[1], 0.0], [c[0] + s[0], c[1] + s[1], s[2] + 0.05], spacing=0.01))
    obj = np.concatenate(objs)
    p = np.r_[floor, obj]
    cfg = ObstaclesConfig(max_boxes=24, walls=False)
    res = find_obstacles(MapInput(p, 0.01), cfg)
    st = res.stats
    assert len(res.scene.boxes) <= 24 and st["boxes_before_budget"] > 24 and st["budget_met"]
    assert st["budget_added_m3"] > 0
    held = np.zeros(len(obj), bool)
    for b in res.scene.boxes:
        held |= b.contains(obj, 1e-6)
    high = obj[:, 2] > 0.03                     # the lowest centimetres are the floor's
    assert held[high].mean() >= 1 - st["noise_share"] - 1e-9 and st["noise_share"] < 0.005
    assert st["covered_share"] >= 1 - st["noise_share"] - 1e-9
    # a larger budget costs less empty space
    res2 = find_obstacles(MapInput(p, 0.01), ObstaclesConfig(max_boxes=64, walls=False))
    assert res2.stats["box_volume_m3"] < st["box_volume_m3"]


def test_covered_matches_a_plain_loop():
    from pipelines.obstacles.boxes import Box, yaw_pose

    rng = np.random.default_rng(14)
    boxes = [Box(yaw_pose(rng.uniform(-np.pi, np.pi), rng.uniform(-1, 1, 3)), rng.uniform(0.1, 0.6, 3), "yaw")
             for _ in range(20)]
    p = rng.uniform(-1.3, 1.3, (5000, 3))
    ref = np.zeros(len(p), bool)
    for b in boxes:
        ref |= b.contains(p)
    assert (covered(p, boxes) == ref).all()
