"""Boxes of two sessions of the same cell agree: the stage is deterministic, a second session's map
(moved by a millimetre, other depth noise) gives the same boxes, each moved by a few mm (median
<= 2.5 mm) when both cut their grids in the same frame, and the agreement measure itself."""
import numpy as np

from pipelines.obstacles import MapInput, find_obstacles
from pipelines.obstacles.agreement import box_agreement, corner_distance
from scanmap.config import ObstaclesConfig
from scanmap.geometry import make_T
from scanmap.obstacles import Box
from test_reconstruct_obstacles import _cell


def test_agreement_of_a_box_with_itself_turned_and_moved():
    a = Box("a", make_T(np.eye(3), [1.0, 2.0, 0.5]), [0.4, 0.2, 1.0])
    c, s = np.cos(np.pi / 2), np.sin(np.pi / 2)
    turned = Box("b", make_T(np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]), [1.0, 2.0, 0.5]), [0.2, 0.4, 1.0])
    moved = Box("c", make_T(np.eye(3), [1.002, 2.0, 0.5]), [0.4, 0.2, 1.0])
    assert corner_distance(a.corners(), turned.corners()[None])[0] < 1e-9
    assert abs(corner_distance(a.corners(), moved.corners()[None])[0] - 0.002) < 1e-9
    ag = box_agreement([a], [moved], tol=0.003)
    assert ag["matched_share"] == 1.0
    assert abs(ag["only_a_m3"] - 0.002 * 0.2 * 1.0) < 2e-4      # the 2 mm slab the other does not hold
    assert box_agreement([a], [moved], tol=0.001)["matched_share"] == 0.0


def test_the_stage_is_deterministic():
    pts, _ = _cell(np.random.default_rng(3))
    runs = [find_obstacles(MapInput(pts, 0.01, registration_error=0.002), ObstaclesConfig()) for _ in range(2)]
    a, b = (r.scene.boxes for r in runs)
    assert len(a) == len(b)
    assert all(np.array_equal(x.T_world_box, y.T_world_box) and np.array_equal(x.size, y.size) for x, y in zip(a, b))


def test_two_sessions_of_one_cell_give_the_same_boxes_within_millimetres():
    """Session B sees the same cell with other depth noise, its map moved by 1 mm (another re-solve of
    the base stations, registered to the same reference frame) and cuts its grid in A's floor frame."""
    pts, _ = _cell(np.random.default_rng(5))
    res_a = find_obstacles(MapInput(pts, 0.01, registration_error=0.002), ObstaclesConfig())
    rng = np.random.default_rng(6)
    pts_b = pts + rng.normal(0, 0.0005, pts.shape) + [0.001, -0.0005, 0.0003]
    res_b = find_obstacles(MapInput(pts_b, 0.01, registration_error=0.002, T_world_grid=res_a.T_world_floor),
                           ObstaclesConfig())
    # no cut, merge or wall comes out otherwise: every box has its match within a few mm; what is left
    # is its extreme points' noise (the 1.1 mm shift, 2 mm depth noise): most are within #20's 3 mm
    ag = box_agreement(res_a.scene.boxes, res_b.scene.boxes, tol=0.004)
    assert ag["matched_share"] == 1.0, ag
    assert ag["match_median_m"] <= 0.0025, ag
    # a millimetre's slab over the faces (the fence's 3.9 x 1.2 m alone: 0.005 m3 of 0.35)
    assert ag["only_a_m3"] < 0.03 * ag["union_a_m3"] and ag["only_b_m3"] < 0.03 * ag["union_b_m3"]



def _half_cylinder(rng, stray_deg: float, r: float = 0.29, n: int = 4000, k: int = 15):
    """Points (n + k, 3) and normals of a pedestal's near half (-90..90 deg round its axis) with k
    flying pixels off the arc near stray_deg (a grazing end: 0 to 3 cm beyond the surface)."""
    th = np.radians(np.r_[rng.uniform(-90.0, 90.0, n), rng.uniform(stray_deg - 4, stray_deg + 4, k)])
    radius = np.r_[np.full(n, r), r + rng.uniform(0.0, 0.03, k)]
    nrm = np.c_[np.cos(th), np.sin(th), np.zeros(n + k)]
    p = np.c_[radius[:, None] * nrm[:, :2], rng.uniform(0.0, 0.76, n + k)] + rng.normal(0.0, 0.001, (n + k, 3))
    return p, nrm


def test_a_round_piece_seen_from_one_side_keeps_its_yaw_when_strays_move_the_ends_of_its_arc():
    from pipelines.obstacles.pieces import min_area_yaw, yaw_box

    rng = np.random.default_rng(12)
    # two sessions see the same half of a pedestal; a few flying pixels sit at one grazing end or the other
    (pa, na), (pb, nb) = _half_cylinder(rng, 92.0), _half_cylinder(rng, -92.0)

    def turn(a, b):
        d = abs(np.degrees(a - b)) % 90
        return min(d, 90 - d)

    assert turn(min_area_yaw(pa[:, :2]), min_area_yaw(pb[:, :2])) > 3.0   # the hull's yaw follows the strays
    ya, yb = yaw_box(pa, na, facing=True)[1], yaw_box(pb, nb, facing=True)[1]
    assert turn(ya, yb) < 1.5
    assert turn(ya, 0.0) < 2.0 and turn(yb, 0.0) < 2.0                    # along the arc's chord
