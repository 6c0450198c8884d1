"""Free corners cut off: a pedestal seen all round becomes a cross of two boxes; a box seen from one
corner (an L of two faces) keeps its unseen inside corner; the budget pays for union volume, and
nothing for what other boxes already hold."""
import numpy as np

from pipelines.obstacles import MapInput, find_obstacles
from pipelines.obstacles.boxes import Box, yaw_pose
from pipelines.obstacles.budget import covered, merge_to_budget
from pipelines.obstacles.corners import best_cross, cut_corners
from scanmap.config import ObstaclesConfig


def _floor(rng, n=20000, half=2.0):
    p = np.c_[rng.uniform(-half, half, (n, 2)), np.zeros(n)]
    return p, np.tile([0.0, 0.0, 1.0], (n, 1))


def _pedestal(rng, r=0.275, h=1.0, centre=(0.6, 0.6), n=20000):
    """Side and top of a cylinder, normals pointing out (towards the cameras that saw it)."""
    th = rng.uniform(0, 2 * np.pi, n)
    side = np.c_[centre[0] + r * np.cos(th), centre[1] + r * np.sin(th), rng.uniform(0, h, n)]
    n_side = np.c_[np.cos(th), np.sin(th), np.zeros(n)]
    rr, ph = r * np.sqrt(rng.uniform(0, 1, n // 4)), rng.uniform(0, 2 * np.pi, n // 4)
    top = np.c_[centre[0] + rr * np.cos(ph), centre[1] + rr * np.sin(ph), np.full(n // 4, h)]
    return np.r_[side, top], np.r_[n_side, np.tile([0.0, 0.0, 1.0], (n // 4, 1))]


def _find(parts):
    p = np.concatenate([a for a, _ in parts])
    n = np.concatenate([b for _, b in parts])
    return p, find_obstacles(MapInput(p, 0.01, normals=n, up=np.array([0.0, 0.0, 1.0])), ObstaclesConfig(walls=False))


def _volume_beyond(boxes, inside_true, reach=0.05, h=0.01):
    """Volume (m3) of the boxes' union farther than `reach` from the true solid (grid of cell h)."""
    lo = np.min([b.corners().min(axis=0) for b in boxes], axis=0)
    hi = np.max([b.corners().max(axis=0) for b in boxes], axis=0)
    g = np.stack(np.meshgrid(*[np.arange(a, z, h) + h / 2 for a, z in zip(lo, hi)], indexing="ij"), -1).reshape(-1, 3)
    in_box = np.zeros(len(g), bool)
    for b in boxes:
        in_box |= b.contains(g)
    return float(np.sum(in_box & ~inside_true(g, reach)) * h ** 3)


def test_a_pedestal_seen_all_round_is_a_cross_that_holds_every_point():
    rng = np.random.default_rng(4)
    ped = _pedestal(rng)
    p, res = _find([_floor(rng), ped])
    boxes = [b for b in res.boxes_F if b.z_range[1] > 0.5]
    assert len(boxes) == 2 and all(b.kind == "yaw" for b in boxes)
    assert covered(ped[0], res.boxes_F, 1e-6).all()                 # every pedestal point in a box
    r = 0.275

    def near(g, reach):
        return (np.hypot(g[:, 0] - 0.6, g[:, 1] - 0.6) <= r + reach) & (g[:, 2] <= 1.0 + reach)

    one_box = Box(yaw_pose(0.0, np.array([0.6, 0.6, 0.5])), np.array([2 * r + 0.02, 2 * r + 0.02, 1.0]), "yaw")
    assert _volume_beyond(boxes, near) < 0.25 * _volume_beyond([one_box], near)


def test_an_l_seen_from_one_corner_keeps_its_inside_corner():
    """Two faces of a 0.6 m box seen from the (-, -) corner: the far corner is behind both faces."""
    rng = np.random.default_rng(5)
    n = 8000
    fx = np.c_[rng.uniform(0, 0.6, n), np.zeros(n), rng.uniform(0, 0.8, n)]      # face y = 0, normal -y
    fy = np.c_[np.zeros(n), rng.uniform(0, 0.6, n), rng.uniform(0, 0.8, n)]      # face x = 0, normal -x
    l_shape = (np.r_[fx, fy], np.r_[np.tile([0.0, -1, 0], (n, 1)), np.tile([-1.0, 0, 0], (n, 1))])
    _, res = _find([_floor(rng), l_shape])
    boxes = [b for b in res.boxes_F if b.z_range[1] > 0.5]
    assert len(boxes) == 1
    assert boxes[0].contains(np.array([[0.58, 0.58, 0.4]])).all()  # the unseen inside corner stays in


def test_best_cross_of_a_disc_and_of_a_square():
    th = np.linspace(0, 2 * np.pi, 2000)
    disc = 0.3 * np.c_[np.cos(th), np.sin(th)]
    u0, u1, v0, v1, area = best_cross(disc, 0.3, 0.3, 0.02)
    assert area < 0.93 * 0.36 and -0.3 < u0 < 0 < u1 < 0.3
    square = np.array([[x, y] for x in np.linspace(-0.3, 0.3, 30) for y in (-0.3, 0.3)])
    assert best_cross(square, 0.3, 0.3, 0.02)[4] >= 0.36 - 1e-9      # nothing to cut


def test_budget_pays_for_the_union_not_the_sum():
    """The two boxes of a cross overlap: merged back, they add the corners, not minus the overlap."""
    cfg = ObstaclesConfig()
    a = Box(yaw_pose(0.0, np.array([0.0, 0.0, 0.5])), np.array([0.4, 0.6, 1.0]), "yaw")
    b = Box(yaw_pose(0.0, np.array([0.0, 0.0, 0.5])), np.array([0.6, 0.4, 1.0]), "yaw")
    out, stats = merge_to_budget([a, b], cfg)
    assert len(out) == 2 and stats["merges"] == 0                   # within budget, a merge costs volume
    inner = Box(yaw_pose(0.0, np.array([0.0, 0.0, 0.5])), np.array([0.2, 0.2, 0.5]), "yaw")
    out, stats = merge_to_budget([a, inner], cfg)
    assert len(out) == 1                                            # a box inside another costs nothing
    assert cut_corners([a], np.zeros((0, 3)), None, cfg) == [a]     # no normals: nothing is cut


def test_budget_merges_over_what_other_boxes_hold():
    """Two boxes with a third over the gap between them: joining the two adds no empty space to the
    union (the third holds the gap), so the budget merges them, not one of them with the third."""
    def box(lo, hi):
        lo, hi = np.array(lo, float), np.array(hi, float)
        return Box(yaw_pose(0.0, 0.5 * (lo + hi)), hi - lo, "yaw", np.zeros(0, np.int64))

    a, b, c = box([0, 0, 0], [1, 1, 1]), box([2, 0, 0], [3, 1, 1]), box([0.9, -0.5, 0], [2.1, 1.5, 1])
    out, stats = merge_to_budget([a, b, c], ObstaclesConfig(max_boxes=2, budget_union=True))
    assert len(out) == 2 and stats["budget_added_empty_m3"] < 1e-9
    assert any(np.allclose(o.size, [3, 1, 1]) for o in out)
    out, _ = merge_to_budget([a, b, c], ObstaclesConfig(max_boxes=2, budget_union=False, budget_regroup_rounds=0))
    assert not any(np.allclose(o.size, [3, 1, 1]) for o in out)   # by volume alone: a or b joins c (regroup.py would undo it)
