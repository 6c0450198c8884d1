"""Obstacles in the reference tracker's frame (issue 20): the floor frame the boxes are cut in is fixed
to the reference, so two sessions of one cell, whose map frames differ by a base-station re-solve,
cut it on the same grid and get the same boxes."""
import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial.transform import Rotation

from pipelines.obstacles import MapInput, find_obstacles
from scanmap import geometry
from scanmap.config import ObstaclesConfig
from test_reconstruct_obstacles import _box_surface


def _cell(rng):
    """A 4 m x 4 m floor, a fence, a table, a crate and a post: (points (n, 3), normals (n, 3))."""
    floor = np.c_[rng.uniform(-2, 2, (12000, 2)), np.zeros(12000)]
    fence = np.c_[np.full(6000, -2.0), rng.uniform(-2, 2, 6000), rng.uniform(0, 1.8, 6000)]
    parts = [(floor, [0, 0, 1.0]), (fence, [1.0, 0, 0])]
    for lo, hi, top in (([-0.8, -0.4, 0.72], [0.8, 0.4, 0.76], True), ([-0.75, -0.03, 0.0], [-0.69, 0.03, 0.72], False),
                        ([0.69, -0.03, 0.0], [0.75, 0.03, 0.72], False), ([0.9, 0.6, 0.0], [1.31, 1.02, 0.47], True),
                        ([-0.4, 1.1, 0.0], [-0.33, 1.17, 1.6], True)):
        parts.append((_box_surface(rng, lo, hi, spacing=0.012, top=top), [1.0, 0, 0]))
    p = np.concatenate([a for a, _ in parts])
    n = np.concatenate([np.tile(b, (len(a), 1)) for a, b in parts])
    return p + rng.normal(0, 0.002, p.shape), n


def _boxes_in_reference(points, normals, T_map_ref, cfg, anchored=True):
    res = find_obstacles(MapInput(points, 0.01, normals=normals, up=np.array([0, 0, 1.0]),
                                  T_world_anchor=T_map_ref if anchored else None), cfg)
    T_ref_map = geometry.invert(T_map_ref)
    return [(T_ref_map @ b.T_world_box, b.size) for b in res.scene.boxes]


def _matched_corner_distances_mm(A, B):
    """Each box of A matched one-to-one to one of B (least total corner distance): the pairs' largest
    corner distances (mm)."""
    s = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    corners = lambda T, size: (s * size / 2) @ T[:3, :3].T + T[:3, 3]
    C = np.array([[1000 * np.linalg.norm(corners(*a)[:, None] - corners(*b)[None], axis=2).min(axis=1).max()
                   for b in B] for a in A])
    i, j = linear_sum_assignment(C)
    return C[i, j]


def test_two_map_frames_of_one_cell_give_the_same_boxes_in_the_reference_frame():
    rng = np.random.default_rng(20)
    p, n = _cell(rng)
    T_map_ref = geometry.make_T(Rotation.from_rotvec([0.4, -0.3, 2.1]).as_matrix(), [-1.2, 1.3, 1.5])
    # session B's map frame: another tracking frame after a base-station re-solve (turned about the
    # vertical and moved; gravity is z in both)
    M = geometry.make_T(Rotation.from_rotvec([0, 0, np.radians(37.0)]).as_matrix(), [0.7312, -0.4127, 0.0])
    cfg = ObstaclesConfig(walls=False, max_boxes=6)
    A = _boxes_in_reference(p, n, T_map_ref, cfg)
    B = _boxes_in_reference(geometry.transform_points(M, p), n @ M[:3, :3].T, M @ T_map_ref, cfg)
    assert len(A) == len(B) >= 4
    assert _matched_corner_distances_mm(A, B).max() < 1e-3
    # each cut on its own map frame's grid: other boxes
    free_A = _boxes_in_reference(p, n, T_map_ref, cfg, anchored=False)
    free_B = _boxes_in_reference(geometry.transform_points(M, p), n @ M[:3, :3].T, M @ T_map_ref, cfg, anchored=False)
    assert _matched_corner_distances_mm(free_A, free_B).max() > 5.0
