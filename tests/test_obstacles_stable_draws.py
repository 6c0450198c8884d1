"""Random choices a second session repeats: subsets and RANSAC draws keyed to a point's cell, a
floor plane that is the fixed point of its least-squares band (not RANSAC's triple), and the
budget's ranking of merges by cost classes."""
import numpy as np

from pipelines.obstacles import stable
from pipelines.obstacles.budget import merge_keys
from pipelines.obstacles.floor import find_floor
from scanmap.config import ObstaclesConfig
from test_obstacles_budget_floor import _office


def test_a_point_left_out_leaves_the_others_draws_alone():
    rng = np.random.default_rng(21)
    p = rng.uniform(-2, 2, (20000, 3))
    keep = rng.random(len(p)) >= 0.01                  # the second session lacks 1 % of the points
    h, h2 = stable.point_hashes(p), stable.point_hashes(p[keep])
    old = np.flatnonzero(keep)                          # index in the second map -> in the first
    a, b = set(stable.subset(h, 5000).tolist()), set(old[stable.subset(h2, 5000)].tolist())
    assert len(a & b) >= 0.98 * 5000                    # drawn by index, the samples would share ~25 %
    da, db = stable.draws(h, 1500), stable.draws(h2, 1500)
    db = np.where(db >= 0, old[np.maximum(db, 0)], -1)
    assert np.mean(da == db) >= 0.97
    assert np.all(stable.draws(h, 1500) == da)          # deterministic
    assert np.mean(stable.draws(h[:100], 300) >= 0) > 0.9   # fewer points than draws: drawn again


def test_the_floor_of_a_second_session_is_the_same_plane():
    rng = np.random.default_rng(22)
    p, n, n_floor = _office(rng)
    rng2 = np.random.default_rng(23)
    keep = rng2.random(len(p)) >= 0.01
    q = p[keep] + rng2.normal(0, 0.0005, (int(keep.sum()), 3)) + [0.001, 0.0, 0.0]
    cfg = ObstaclesConfig()
    fa = find_floor(p, n, np.array([0, 0, 1.0]), True, 1e-4, cfg)
    fb = find_floor(q, n[keep], np.array([0, 0, 1.0]), True, 1e-4, cfg)
    assert np.degrees(np.arccos(min(1.0, fa.normal @ fb.normal))) < 0.01
    assert abs(fa.offset - fb.offset) < 0.0005
    assert np.degrees(np.arccos(fa.normal @ n_floor)) < 0.5


def test_merges_of_nearly_equal_cost_rank_alike_and_free_ones_first():
    mid = np.array([[0.0, 0, 0], [1.0, 0, 0], [0.0, 0, 0], [0.0, 0, 0]])
    rank, tie = merge_keys(np.array([0.0110, 0.0111, 0.0, 0.02]), mid, 0.25)
    assert rank[0] == rank[1] and rank[2] == -1 and rank[3] > rank[0]
    assert tie[1] > tie[0]                              # ordered by where they are, not by cost
    rank0, _ = merge_keys(np.array([0.0100, 0.0101]), mid[:2], 0.0)
    assert rank0[0] < rank0[1]


def test_a_wall_behind_many_table_tops_is_found():
    """Larger horizontal and tilted planes (table tops, floor strips, planes through several tops)
    neither use up the wall search's tries (3 x max_walls) nor take the wall's points first: the
    wall search tries vertical planes only. Before, this wall came up last with 78 % of its points,
    and on the real slice whether a smaller wall came up at all differed from session to session."""
    from pipelines.obstacles.walls import find_walls

    rng = np.random.default_rng(24)
    corners = [(x, y) for x in (-3.0, -1.5, 0.0, 1.5) for y in (-2.0, 0.0)]
    heights = [0.9, 0.3, 1.5, 0.6, 1.2, 1.8, 0.45, 1.05]      # apart, and on no common tilted plane
    tops = [np.c_[rng.uniform(x, x + 0.8, 3000), rng.uniform(y, y + 0.8, 3000), np.full(3000, z)]
            for (x, y), z in zip(corners, heights)]
    wall = np.c_[rng.uniform(-0.8, 0.8, 2000), np.full(2000, 2.5), rng.uniform(0.0, 1.2, 2000)]
    p = np.concatenate(tops + [wall]) + rng.normal(0, 0.003, (8 * 3000 + 2000, 3))
    walls = find_walls(p, ObstaclesConfig(max_walls=2, wall_sample=0))
    assert len(walls) == 1
    assert np.mean(np.isin(np.arange(8 * 3000, len(p)), walls[0])) > 0.95
