"""Exact union volumes of gravity-aligned boxes (pipelines/obstacles/exact.py), which the regroup's
moves are checked on: a gap thinner than a lattice cell counts at its true volume."""
import numpy as np

from pipelines.obstacles.boxes import Box, yaw_pose
from pipelines.obstacles.exact import union_change_exact, union_volume_exact
from pipelines.obstacles.union import union_volume
from scanmap.geometry import make_T


def _box(lo, hi, yaw=0.0):
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    return Box(yaw_pose(yaw, 0.5 * (lo + hi)), hi - lo, "yaw")


def test_union_of_overlapping_and_turned_boxes():
    a, b = _box([0, 0, 0], [1, 1, 1]), _box([0.5, 0, 0.5], [1.5, 1, 1.5])
    assert abs(union_volume_exact([a, b]) - 1.75) < 1e-12
    # a box turned 45 deg about its own centre inside a larger one adds nothing
    c = _box([0.3, 0.3, 0.2], [0.7, 0.7, 0.8], yaw=np.pi / 4)
    assert abs(union_volume_exact([a, c]) - 1.0) < 1e-12
    # the same turned box alone, and apart from a: volumes add
    d = _box([3.3, 0.3, 0.2], [3.7, 0.7, 0.8], yaw=np.pi / 4)
    assert abs(union_volume_exact([a, d]) - 1.0 - 0.4 * 0.4 * 0.6) < 1e-12


def test_random_boxes_agree_with_a_fine_lattice():
    rng = np.random.default_rng(3)
    boxes = [_box(lo, lo + rng.uniform(0.1, 0.6, 3), rng.uniform(0, np.pi)) for lo in rng.uniform(0, 1, (12, 3))]
    # a 1 cm lattice's error is about the boxes' surface times half a cell: a few percent here
    assert abs(union_volume_exact(boxes) - union_volume(boxes, 0.01)) < 0.03 * union_volume_exact(boxes)


def test_a_thin_gap_counts_in_full():
    # two slabs 5 cm apart merged into one box: the change is the 0.05 m3 gap, which a 4 cm lattice
    # of cell centres reads as 0.04
    s0, s1 = _box([0, 0, 0], [0.05, 1, 1]), _box([0.1, 0, 0], [0.15, 1, 1])
    far = _box([5, 0, 0], [5.1, 1, 1])
    assert abs(union_change_exact([s0, s1], [_box([0, 0, 0], [0.15, 1, 1])], [far]) - 0.05) < 1e-12
    assert abs(union_volume([s0, s1, _box([0, 0, 0], [0.15, 1, 1])], 0.04) - 0.15) > 0.005


def test_a_box_already_held_changes_nothing_and_a_tilted_one_is_not_exact():
    big, small = _box([0, 0, 0], [1, 1, 1]), _box([0.2, 0.2, 0.2], [0.4, 0.4, 0.4])
    assert union_change_exact([], [small], [big]) == 0.0
    tilted = Box(make_T(np.array([[1.0, 0, 0], [0, 0.8, -0.6], [0, 0.6, 0.8]]), np.full(3, 0.5)), np.full(3, 0.2), "oriented")
    assert union_change_exact([], [small], [big, tilted]) is None
    assert union_change_exact([], [_box([5, 5, 5], [6, 6, 6])], [tilted]) == 1.0
