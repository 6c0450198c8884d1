"""The budget's near-space weighting: empty space that hugs occupied points is cheap to merge into,
open space between obstacles is not (the evaluation counts only space > 5 cm from an obstacle)."""
import numpy as np
import pytest

from pipelines.obstacles.boxes import Box, yaw_pose
from pipelines.obstacles.budget import merge_to_budget
from pipelines.obstacles.nearness import NearCells, weights
from scanmap.config import ObstaclesConfig


def _box(lo, hi, i):
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    return Box(yaw_pose(0.0, 0.5 * (lo + hi)), hi - lo, "yaw", np.array([i]))


def _face(x, y, z, step=0.01):
    """Points on an axis-aligned rectangle: two of x, y, z are ranges (lo, hi), one a value."""
    axes = [np.arange(a[0], a[1] + 1e-9, step) if isinstance(a, tuple) else np.array([a]) for a in (x, y, z)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)


def test_near_cells_radius_and_outside():
    near = NearCells(np.array([[0.0, 0.0, 0.0]]), 0.02, 0.03)
    q = np.array([[0.0, 0.0, 0.0], [0.02, 0.02, 0.0], [0.06, 0.0, 0.0], [5.0, 5.0, 5.0]])
    assert near.near(q).tolist() == [True, True, False, False]
    assert weights(near, q, 0.1).tolist() == [0.1, 0.1, 1.0, 1.0]
    assert weights(None, q, 0.1).tolist() == [1.0] * 4


@pytest.mark.parametrize("rounds", [0, 1])
@pytest.mark.parametrize("union", [True, False])
def test_merges_spend_the_budget_on_space_near_the_points(union, rounds):
    # pair 1: two slabs 5 cm apart (0.05 m3 between them, all of it within 2.5 cm of their faces);
    # pair 2: two plates 45 cm apart (0.045 m3 between them, most of it open space)
    boxes = [_box([0, 0, 0], [0.05, 1, 1], 0), _box([0.1, 0, 0], [0.15, 1, 1], 1),
             _box([5, 0, 0], [5.1, 1, 0.1], 2), _box([5, 0, 0.55], [5.1, 1, 0.65], 3)]
    pts = np.vstack([_face(0.05, (0, 1), (0, 1)), _face(0.1, (0, 1), (0, 1)),
                     _face((5, 5.1), (0, 1), 0.1), _face((5, 5.1), (0, 1), 0.55)])
    # the regroup's moves (rounds 1) must not undo the right merges: its 4 cm lattice reads the
    # slabs' 5 cm gap as 0.04 m3, the exact volumes as 0.05
    cfg = ObstaclesConfig(max_boxes=3, budget_union=union, budget_regroup_rounds=rounds)
    plain, _ = merge_to_budget(list(boxes), cfg)
    weighed, _ = merge_to_budget(list(boxes), cfg, NearCells(pts, cfg.grid, cfg.budget_near_m))
    merged = lambda out: sorted(int(i) for b in out if len(b.members) == 2 for i in b.members)   # noqa: E731
    assert merged(plain) == [2, 3]
    assert merged(weighed) == [0, 1]
