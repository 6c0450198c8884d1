"""The union-aware budget as the default path: its batched exact refinements merge exactly as one at
a time would, the flat lattice test agrees with a plain loop, and a cluttered pool comes down to the
budget with every box's space still held."""
import numpy as np

from pipelines.obstacles import budget
from pipelines.obstacles.boxes import Box, yaw_pose
from pipelines.obstacles.union import held_elsewhere, lattice
from scanmap.config import ObstaclesConfig


def _pool(seed, n=150):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        yaw = rng.choice([0.0, 0.0, 0.4, 1.1])
        centre = np.r_[rng.uniform(-1.5, 1.5, 2), rng.uniform(0.1, 1.0)]
        out.append(Box(yaw_pose(yaw, centre), rng.uniform(0.05, 0.4, 3), "yaw", np.array([len(out)])))
    return out


def _signature(boxes):
    return sorted((tuple(np.round(b.T[:3, 3], 9)), tuple(np.round(b.size, 9))) for b in boxes)


def test_batched_refinements_merge_as_one_at_a_time(monkeypatch):
    cfg = ObstaclesConfig(max_boxes=20, budget_union=True)
    batched, st = budget.merge_to_budget(_pool(1), cfg)
    monkeypatch.setattr(budget, "_REFINE_BATCH", 1)
    single, _ = budget.merge_to_budget(_pool(1), cfg)
    assert len(batched) == 20 and st["budget_met"]
    assert _signature(batched) == _signature(single)
    # every input box lies in an output box (a merge holds both)
    corners = np.concatenate([b.corners() for b in _pool(1)])
    held = np.zeros(len(corners), bool)
    for b in batched:
        held |= b.contains(corners, 1e-6)
    assert held.all()


def test_flat_lattice_test_agrees_with_a_loop():
    boxes = _pool(2, 40)
    pool = budget._Pool(boxes)
    I, J = np.arange(0, 10), np.arange(10, 20)
    y = np.c_[pool.yaws[I], pool.yaws[J], np.zeros(10)]
    from pipelines.obstacles.union import hull_fits, _reach
    yaw, centre, size = hull_fits(np.concatenate([pool.corners[I], pool.corners[J]], axis=1), y)
    pts = lattice(yaw, centre, size)
    mask = np.random.default_rng(3).random(pts.shape[:2]) < 0.7
    r = _reach(yaw, size)
    got = held_elsewhere(pts, centre - r, centre + r, np.c_[I, J], pool.live, mask)
    want = np.zeros_like(got)
    for k in range(10):
        for t, b in enumerate(boxes):
            if t not in (I[k], J[k]):
                want[k] |= b.contains(pts[k], 1e-9)
    assert np.array_equal(got, want & mask)


def test_union_volume_counts_an_overlap_once_and_the_budget_reports_it():
    from pipelines.obstacles.union import union_volume

    a = Box(yaw_pose(0.0, np.array([0.0, 0.0, 0.5])), np.array([1.0, 1.0, 1.0]), "yaw")
    b = Box(yaw_pose(0.0, np.array([0.5, 0.0, 0.5])), np.array([1.0, 1.0, 1.0]), "yaw")
    turned = Box(yaw_pose(0.6, np.array([3.0, 0.0, 0.5])), np.array([0.8, 0.4, 1.0]), "yaw")
    assert abs(union_volume([a, b], 0.02) - 1.5) < 0.01                  # summed: 2.0
    assert abs(union_volume([turned], 0.02) - 0.32) < 0.01
    out, st = budget.merge_to_budget(_pool(3), ObstaclesConfig(max_boxes=20))
    assert abs(st["box_union_m3"] - union_volume(out, 0.04)) < 1e-9
    assert abs(st["budget_added_m3"] - (st["box_union_m3"] - st["union_before_budget_m3"])) < 1e-9
    assert 0 < st["budget_added_m3"] < sum(b.volume for b in out) - st["volume_before_budget_m3"]
