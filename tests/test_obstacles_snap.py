"""Boxes grown onto a grid fixed in the cell (pipelines/obstacles/snap.py): each holds the box it came
from, and two boxes a few millimetres apart (two sessions' maps) become the same box."""
import numpy as np

from pipelines.obstacles.boxes import Box, yaw_of, yaw_pose
from pipelines.obstacles.snap import snap_box


def _corners_inside(outer: Box, inner: Box) -> bool:
    return bool(outer.contains(inner.corners(), 1e-9).all())


def test_snapped_boxes_hold_their_box_and_agree_between_sessions():
    rng = np.random.default_rng(3)
    same = 0
    for _ in range(200):
        yaw = rng.uniform(-np.pi, np.pi)
        centre, size = rng.uniform(-2, 2, 3), rng.uniform(0.05, 1.0, 3)
        a = Box(yaw_pose(yaw, centre), size, "yaw")
        # the second session: faces 1 mm off, the yaw 0.05 deg off
        b = Box(yaw_pose(yaw + np.radians(0.05), centre + rng.normal(0, 0.001, 3)), size + rng.normal(0, 0.001, 3), "yaw")
        sa, sb = snap_box(a, 0.02, np.radians(1.0)), snap_box(b, 0.02, np.radians(1.0))
        assert _corners_inside(sa, a) and _corners_inside(sb, b)
        assert np.all(sa.size <= size + 2 * 0.02 + 2 * np.sin(np.radians(0.5)) * size.max() + 1e-9)   # a pitch, a half step of yaw
        assert abs(np.degrees(yaw_of(sa.T)) / 1.0 - round(np.degrees(yaw_of(sa.T)))) < 1e-6
        same += np.allclose(sa.corners(), sb.corners(), atol=1e-9)
    assert same >= 0.6 * 200        # most pairs coincide exactly (153 of 200; before: none)


def test_a_box_on_the_grid_stays_and_an_oriented_one_is_left_alone():
    a = Box(yaw_pose(0.0, np.array([0.1, 0.2, 0.3])), np.array([0.2, 0.4, 0.6]), "yaw")
    s = snap_box(a, 0.02, np.radians(1.0))
    assert np.allclose(s.T, a.T) and np.allclose(s.size, a.size)
    T = np.eye(4)
    T[:3, :3] = [[1, 0, 0], [0, np.cos(0.3), -np.sin(0.3)], [0, np.sin(0.3), np.cos(0.3)]]
    o = Box(T, np.array([0.3, 0.3, 0.3]), "oriented")
    assert snap_box(o, 0.02, 0.0) is o
