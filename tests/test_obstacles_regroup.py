"""The budget's regroup moves (pipelines/obstacles/regroup.py): the count stays, every box before the
budget stays held, the boxes' weighed union never grows, and a greedy grouping that joins far
pieces is undone."""
import numpy as np

from pipelines.obstacles import budget
from pipelines.obstacles.boxes import Box, yaw_pose
from pipelines.obstacles.regroup import _Lattice, best_split, group_box, regroup
from pipelines.obstacles.union import union_volume
from scanmap.config import ObstaclesConfig


def _box(x, y, z=0.2, s=0.1, yaw=0.0, k=0):
    return Box(yaw_pose(yaw, np.array([x, y, z])), np.full(3, s), "yaw", np.array([k]))


def _held(leaves, boxes):
    corners = np.concatenate([b.corners() for b in leaves])
    held = np.zeros(len(corners), bool)
    for b in boxes:
        held |= b.contains(corners, 1e-6)
    return held.all()


def test_a_bad_grouping_is_undone():
    # two pairs of boxes 0.2 m apart; the greedy grouping joined one of each pair across 2 m
    leaves = [_box(0, 0, k=0), _box(0.2, 0, k=1), _box(0, 2, k=2), _box(0.2, 2, k=3)]
    bad = [np.array([0, 2]), np.array([1]), np.array([3])]
    out = regroup(leaves, bad, None, 1.0, 0.02, 2)
    assert len(out) == 3 and _held(leaves, out)
    # split {0, 2}, merge {0} with {1}: 0.3 x 0.1 x 0.1 + two leaves
    assert abs(sum(b.volume for b in out) - 0.005) < 1e-9


def test_group_box_holds_its_leaves_at_the_best_yaw():
    leaves = [_box(0, 0, yaw=0.4, k=0), _box(0.3, 0.1, yaw=0.4, k=1)]
    b = group_box(leaves, np.array([0, 1]))
    assert _held(leaves, [b])
    assert abs(float(np.arctan2(b.T[1, 0], b.T[0, 0])) % (np.pi / 2) - 0.4) < 1e-6 or b.volume < 0.3 * 0.2 * 0.1
    assert np.array_equal(np.sort(b.members), [0, 1])


def test_best_split_cuts_at_the_gap():
    leaves = [_box(x, 0, k=k) for k, x in enumerate([0, 0.1, 0.2, 1.5, 1.6])]
    a, b = best_split(leaves, np.arange(5))
    assert sorted(map(sorted, (a.tolist(), b.tolist()))) == [[0, 1, 2], [3, 4]]


def test_lattice_change_is_exact_and_reverts():
    lat = _Lattice(np.full(3, -1.0), np.full(3, 1.0), 0.05, None, 1.0)
    a, b = lat.cells(_box(0, 0, 0, 0.5)), lat.cells(_box(0.25, 0, 0, 0.5))
    v, near = lat.change([], [a, b])
    assert abs(v - 0.5 ** 3 * 1.5) < 1e-9 and near == 0.0
    assert abs(lat.change([a], [])[0] + 0.5 ** 3 * 0.5) < 1e-9
    lat.change([], [a])
    assert abs(lat.change([a, b], [])[0]) - 0.5 ** 3 * 1.5 < 1e-9 and not lat.count.any()


def test_budget_with_regroup_keeps_count_and_cover_and_shrinks_the_union():
    rng = np.random.default_rng(4)
    pool = [_box(*rng.uniform(-1.5, 1.5, 2), rng.uniform(0.1, 1.0), rng.uniform(0.05, 0.3),
                 rng.choice([0.0, 0.5]), k) for k in range(120)]
    off, _ = budget.merge_to_budget(pool, ObstaclesConfig(max_boxes=24, budget_regroup_rounds=0))
    on, st = budget.merge_to_budget(pool, ObstaclesConfig(max_boxes=24, budget_regroup_rounds=2))
    assert len(on) == len(off) == 24 and st["budget_met"]
    assert _held(pool, on)
    assert union_volume(on, 0.02) <= union_volume(off, 0.02) + 1e-9
