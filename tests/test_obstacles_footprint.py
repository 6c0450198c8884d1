"""An L or a U of thin panels with the floor seen inside becomes a few boxes that leave its open
inside free (pipelines/obstacles/footprint.py), and still hold every point; a box seen from one
corner, whose inside floor nobody saw, keeps its inside."""
import numpy as np

from pipelines.obstacles import MapInput, find_obstacles
from pipelines.obstacles.budget import covered
from pipelines.obstacles.footprint import largest_rect, merge_rects, rect_cover
from scanmap.config import ObstaclesConfig


def _panel(rng, lo, hi, normal, n=6000):
    """Points on the faces of an axis-aligned slab lo..hi (3,), each face's normal pointing out
    along `normal` or its opposite (both sides seen)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    p = rng.uniform(lo, hi, (n, 3))
    ax = int(np.argmax(np.abs(normal)))
    side = rng.uniform(size=n) < 0.5
    p[:, ax] = np.where(side, lo[ax], hi[ax])
    nrm = np.zeros((n, 3))
    nrm[:, ax] = np.where(side, -1.0, 1.0)
    return p, nrm


def _floor(rng, keep, n=40000, half=2.0):
    p = np.c_[rng.uniform(-half, half, (n, 2)), np.zeros(n)]
    p = p[keep(p)]
    return p, np.tile([0.0, 0.0, 1.0], (len(p), 1))


def _u_guard(rng):
    """Three 3 cm panels 1 m long, 0.6 m high: x = 0 and x = 1 (along y), y = 1 (along x); open to -y."""
    return [_panel(rng, [0, 0, 0.03], [0.03, 1, 0.6], [1, 0, 0]),
            _panel(rng, [0.97, 0, 0.03], [1.0, 1, 0.6], [1, 0, 0]),
            _panel(rng, [0, 0.97, 0.03], [1.0, 1.0, 0.6], [0, 1, 0])]


def _find(parts):
    p = np.concatenate([a for a, _ in parts])
    n = np.concatenate([b for _, b in parts])
    return find_obstacles(MapInput(p, 0.01, normals=n, up=np.array([0.0, 0.0, 1.0])), ObstaclesConfig(walls=False))


def test_a_u_guard_leaves_its_open_inside_free():
    rng = np.random.default_rng(7)
    guard = _u_guard(rng)
    # the floor inside the U is seen, but for a shadow of the panel at x = 1 (a strip 20 cm wide)
    res = _find([_floor(rng, lambda q: ~((q[:, 0] > 0.75) & (q[:, 0] < 0.97) & (q[:, 1] > 0.2) & (q[:, 1] < 0.97)))] + guard)
    pts = np.concatenate([a for a, _ in guard])
    assert covered(pts, res.boxes_F, 1e-6).all()                      # every panel point in a box
    tall = [b for b in res.boxes_F if b.z_range[1] > 0.3]
    assert 3 <= len(tall) <= 4
    centre = np.array([[0.4, 0.45, 0.3]])
    assert not any(b.contains(centre).any() for b in tall)            # the U's inside is free
    assert sum(b.volume for b in tall) < 0.45 * 1.0 * 1.0 * 0.6


def _tall_u_guard(rng, inner_share):
    """The U of _u_guard 1.6 m high, its panels' inner faces seen in inner_share of their points (the
    rest from outside), and the floor seen round it but nowhere inside it (looked into through its
    open side from too far or too high)."""
    guard = [_panel(rng, [0, 0, 0.03], [0.03, 1, 1.6], [1, 0, 0]),
             _panel(rng, [0.97, 0, 0.03], [1.0, 1, 1.6], [1, 0, 0]),
             _panel(rng, [0, 0.97, 0.03], [1.0, 1.0, 1.6], [0, 1, 0])]
    centre = np.array([0.5, 0.5, 0.0])
    for p, nrm in guard:
        inward = rng.uniform(size=len(p)) < inner_share
        towards = np.sign(np.einsum("ij,ij->i", nrm, centre - p))
        nrm *= np.where(inward, towards, -towards)[:, None]
    floor = _floor(rng, lambda q: ~((q[:, 0] > -0.02) & (q[:, 0] < 1.02) & (q[:, 1] > -0.02) & (q[:, 1] < 1.02)))
    return guard, floor


def test_a_tall_u_guard_looked_into_leaves_its_inside_free_without_its_floor_seen():
    """Seeds with a tall guard (47521-like: 1.6 m panels, 48 % of its points facing in, no floor seen
    inside) kept one box round the whole U, 0.5 m3 of it empty. Its inner faces seen say its inside
    was looked through: the cover leaves it free; the panel points stay in boxes (but the few at its
    open ends the piece's trim left to the budget, which calls some of them noise)."""
    rng = np.random.default_rng(11)
    guard, floor = _tall_u_guard(rng, 0.35)
    res = _find([floor] + guard)
    pts = np.concatenate([a for a, _ in guard])
    assert covered(pts, res.boxes_F, 1e-6).mean() > 0.995
    tall = [b for b in res.boxes_F if b.z_range[1] > 1.0]
    assert not any(b.contains(np.array([[0.5, 0.45, 0.8]])).any() for b in tall)
    assert sum(b.volume for b in tall) < 0.45 * 1.0 * 1.0 * 1.6


def test_a_tall_u_guard_seen_from_outside_only_keeps_its_inside():
    """The same U with only its outer faces seen (a few strays facing in) and no floor inside: nothing
    says its inside was looked into, so it is not left free."""
    rng = np.random.default_rng(12)
    guard, floor = _tall_u_guard(rng, 0.05)
    res = _find([floor] + guard)
    tall = [b for b in res.boxes_F if b.z_range[1] > 1.0]
    assert any(b.contains(np.array([[0.5, 0.45, 0.8]])).any() for b in tall)


def test_a_box_seen_from_one_corner_keeps_its_inside():
    """Two faces of a 0.8 m box seen from the (-, -) side; the floor round it seen, under it not."""
    rng = np.random.default_rng(8)
    faces = [_panel(rng, [0, 0, 0.03], [0.8, 0.0, 0.7], [0, 1, 0]), _panel(rng, [0, 0, 0.03], [0.0, 0.8, 0.7], [1, 0, 0])]
    for p, nrm in faces:                                              # only the outer sides were seen
        nrm[:] = -np.abs(nrm)
    res = _find([_floor(rng, lambda q: ~((q[:, 0] > 0) & (q[:, 0] < 0.8) & (q[:, 1] > 0) & (q[:, 1] < 0.8)))] + faces)
    tall = [b for b in res.boxes_F if b.z_range[1] > 0.3]
    assert len(tall) == 1 and tall[0].contains(np.array([[0.7, 0.7, 0.4]])).all()


def test_rectangles_of_a_u_and_their_merges():
    U = np.zeros((10, 12), bool)
    U[:, :2] = U[:, -2:] = U[-2:, :] = True
    assert largest_rect(U) == (8, 10, 0, 12, 24)
    rects = rect_cover(U, 12)
    cover = np.zeros_like(U)
    for i0, i1, j0, j1 in rects:
        cover[i0:i1, j0:j1] = True
    assert len(rects) == 3 and (cover == U).all()
    assert rect_cover(np.eye(12, dtype=bool), 5) is None              # ragged: more rectangles than allowed
    assert len(merge_rects(rects, U.shape, 3, 0.0)) == 3              # every merge would add the inside
    merged = merge_rects(rects, U.shape, 2, 0.0)    # down to 2: the one that adds the inside, then a free one
    assert merged == [[0, 10, 0, 12]]


def test_a_large_u_is_cut_on_coarser_cells():
    """A 10 m U (500 x 500 cells of 2 cm): the cover runs on at most footprint._MAX_CELLS cells a side."""
    from pipelines.obstacles.boxes import Box, yaw_pose
    from pipelines.obstacles.footprint import LowGrid, footprint_boxes

    rng = np.random.default_rng(1)
    n = 20000
    walls = np.r_[np.c_[rng.uniform(0, 10, n), rng.uniform(0, 0.05, n), rng.uniform(0.05, 1, n)],
                  np.c_[rng.uniform(0, 0.05, n), rng.uniform(0, 10, n), rng.uniform(0.05, 1, n)],
                  np.c_[rng.uniform(9.95, 10, n), rng.uniform(0, 10, n), rng.uniform(0.05, 1, n)]]
    fx, fy = np.meshgrid(np.arange(0.01, 10, 0.02), np.arange(0.01, 10, 0.02))      # a voxel map's floor
    p = np.r_[walls, np.c_[fx.ravel(), fy.ravel(), np.zeros(fx.size)]]
    box = Box(yaw_pose(0.0, np.array([5.0, 5.0, 0.525])), np.array([10.0, 10.0, 0.95]), "yaw", np.arange(len(walls)))
    out = footprint_boxes(box, p, LowGrid(p, 0.02), ObstaclesConfig())
    assert len(out) == 3 and covered(walls, out, 1e-6).all()
    assert sum(b.volume for b in out) < 0.1 * box.volume



def test_a_thin_panels_inner_face_says_its_inside_was_looked_through():
    """footprint._behind on a 20 x 20 cell footprint whose region x > 0.1 borders one column of
    panel cells holding both faces (a thin panel; session 8's fresh cell 86690, an L guard: 31-36 %
    of the rim's points faced its inside). Its inner face seen keeps the region free; a box's faces
    seen from outside only put it behind them."""
    from pipelines.obstacles.footprint import _behind, _rim_cosines

    rng = np.random.default_rng(3)
    cell = (0.02, 0.02)
    occ = np.zeros((20, 20), bool)
    occ[4] = True                                                   # the panel's cells: u in [-0.12, -0.1)
    region = np.zeros((20, 20), bool)
    region[5:] = True
    n = 400
    uv = np.c_[rng.uniform(-0.12, -0.10, n), rng.uniform(-0.2, 0.2, n)]
    for inner, behind_15, behind_median in ((0.3, False, True), (0.0, True, True), (0.6, False, False)):
        nrm = np.c_[np.where(rng.uniform(size=n) < inner, 1.0, -1.0), np.zeros(n)]
        cos = _rim_cosines(region, occ, uv, nrm, (0.2, 0.2), cell)
        assert _behind(cos, 0.3, 0.15) == behind_15, inner
        assert _behind(cos, 0.3, 1.0) == behind_median, inner



def test_a_u_guard_round_a_lower_machine_leaves_the_space_above_the_machine_free():
    """The U's inside filled by a machine 0.3 m high (fresh cell 89758: guard_2 round machine_3, one
    0.56 x 1.2 x 0.93 m box with 0.26 m3 of excess): the footprint is full, so its cover finds no
    free inside. stepped_boxes: the box below the machine's top and the panels' cover above it; the
    space over the machine is free, every point still in a box."""
    from pipelines.obstacles.boxes import Box, yaw_pose
    from pipelines.obstacles.footprint import LowGrid, footprint_boxes, stepped_boxes

    rng = np.random.default_rng(11)
    top = np.c_[rng.uniform(0.03, 0.97, (8000, 2)), np.full(8000, 0.3)]
    parts = _u_guard(rng) + [(top, np.tile([0.0, 0.0, 1.0], (len(top), 1))),
                             _panel(rng, [0.03, 0.0, 0.03], [0.97, 0.0, 0.3], [0, 1, 0])]
    p = np.concatenate([a for a, _ in parts])
    n = np.concatenate([b for _, b in parts])
    floor, _ = _floor(rng, lambda q: ~((q[:, 0] > 0) & (q[:, 0] < 1) & (q[:, 1] > 0) & (q[:, 1] < 1)))
    low, cfg = LowGrid(np.r_[p, floor], 0.02), ObstaclesConfig()
    box = Box(yaw_pose(0.0, np.array([0.5, 0.5, 0.315])), np.array([1.0, 1.0, 0.57]), "yaw", np.arange(len(p)))
    assert footprint_boxes(box, p, low, cfg, n) is None                # the machine fills the footprint
    out = stepped_boxes(box, p, n, low, cfg)
    assert out is not None and 3 <= len(out) <= 5
    assert covered(p, out, 1e-6).all()
    assert not any(b.contains(np.array([[0.5, 0.45, 0.45]])).any() for b in out)   # over the machine
    assert sum(b.volume for b in out) < 0.75 * box.volume
    # without the machine no inner top surface is there to step at (the footprint cover's case)
    guard = Box(box.T.copy(), box.size.copy(), "yaw", np.arange(len(p) - 8000 - 6000))
    assert stepped_boxes(guard, p, n, low, cfg) is None
