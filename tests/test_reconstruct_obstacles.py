"""Obstacles: floor as a plane, a table split into top and legs, walls as thin boxes, all conservative."""
import numpy as np
import pytest

from pipelines.obstacles import MapInput, find_obstacles
from scanmap.config import ObstaclesConfig


def _box_surface(rng, lo, hi, spacing=0.01, top=True, bottom=False):
    """Points on the faces of an axis-aligned box (sides + top)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    pts = []
    for axis in range(3):
        for side, val in ((0, lo[axis]), (1, hi[axis])):
            if axis == 2 and ((side == 1 and not top) or (side == 0 and not bottom)):
                continue
            o = [a for a in range(3) if a != axis]
            n = max(int(np.prod((hi - lo)[o]) / spacing ** 2), 20)
            p = np.empty((n, 3))
            p[:, axis] = val
            for a in o:
                p[:, a] = rng.uniform(lo[a], hi[a], n)
            pts.append(p)
    return np.concatenate(pts)


def _cell(rng, yaw=0.4):
    floor = np.column_stack([rng.uniform(-2, 2, 40000), rng.uniform(-2, 2, 40000), np.zeros(40000)])
    parts = [floor]
    # table 1.0 x 0.6, top 0.72..0.76, legs 4 cm, rotated by yaw around its centre (0.5, 0.3)
    table = [_box_surface(rng, [-0.5, -0.3, 0.72], [0.5, 0.3, 0.76], bottom=True)]
    for sx in (-1, 1):
        for sy in (-1, 1):
            cx, cy = sx * 0.45, sy * 0.25
            table.append(_box_surface(rng, [cx - 0.02, cy - 0.02, 0.0], [cx + 0.02, cy + 0.02, 0.72], top=False))
    table = np.concatenate(table)
    c, s = np.cos(yaw), np.sin(yaw)
    table[:, :2] = table[:, :2] @ np.array([[c, s], [-s, c]]) + [0.5, 0.3]
    parts.append(table)
    parts.append(_box_surface(rng, [-1.2, -1.0, 0.0], [-0.8, -0.6, 0.5]))          # a crate
    parts.append(_box_surface(rng, [-1.9, -1.9, 0.0], [-1.88, 1.9, 1.2]))          # a fence panel
    pts = np.concatenate(parts)
    pts += rng.normal(0, 0.002, pts.shape)
    noise = rng.uniform([-2, -2, 0.2], [2, 2, 1.5], (15, 3))                      # sparse outliers
    return np.concatenate([pts, noise]), table


def test_table_is_split_and_everything_is_covered():
    rng = np.random.default_rng(0)
    pts, table = _cell(rng)
    res = find_obstacles(MapInput(pts, 0.01, registration_error=0.002), ObstaclesConfig())
    scene = res.scene
    assert len(scene.planes) == 1 and abs(scene.planes[0].normal[2]) > 0.999
    assert abs(scene.planes[0].offset) < 0.005
    # coverage: every non-floor, non-outlier point inside some box (5 mm tolerance)
    obj = pts[40000:-15]
    obj = obj[obj[:, 2] > 0.01]  # the lowest centimetre is indistinguishable from the noisy floor
    inside = np.zeros(len(obj), bool)
    for b in scene.boxes:
        inside |= b.contains(obj, tolerance=0.005)
    assert inside.mean() >= 0.999, inside.mean()
    # tight: the table (1.0 x 0.6 x 0.76 = 0.456 m3 as one box) costs far less as top + legs
    table_boxes = [b for b in scene.boxes if np.any(b.contains(table, 0.0))]
    vol = sum(b.volume for b in table_boxes)
    assert len(table_boxes) >= 5 and vol < 0.15, (len(table_boxes), vol)
    # a yawed table gets yawed boxes
    top = max(table_boxes, key=lambda b: b.volume)
    x_axis = top.T_world_box[:3, 0]
    ang = np.degrees(np.arctan2(x_axis[1], x_axis[0])) % 90
    assert min(abs(ang - 22.9), abs(ang - 22.9 - 90)) < 3 or min(abs(ang - 67.1), abs(ang - 67.1 + 90)) < 3, ang
    # the fence is one thin box
    assert any(b.size.min() < 0.08 and b.size.max() > 3.5 for b in scene.boxes)
    # the sparse outliers are not obstacles: total volume stays small
    assert sum(b.volume for b in scene.boxes) < 0.5
    assert res.stats["noise_points"] >= 10


def test_too_few_points_is_a_clear_error():
    from scanmap.errors import ScanmapError

    with pytest.raises(ScanmapError, match="too few"):
        find_obstacles(MapInput(np.zeros((10, 3)), 0.01), ObstaclesConfig())
