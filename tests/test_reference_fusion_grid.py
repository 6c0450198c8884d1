"""The fused map's voxel grid fixed to the reference tracker (pipelines.reconstruct.fusion_stage's
T_grid_world, pipelines.reference.grid_frame): two sessions of one cell, whose map frames differ by a
base-station re-solve, fuse the same surface points into the same voxels of the reference frame."""
import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from scanmap import geometry
from scanmap.config import FusionConfig, ReferenceConfig

from pipelines.clouds import Cloud
from pipelines.reconstruct import fusion_stage
from pipelines.reference import grid_frame


class _View:
    name = "synthetic"

    def __init__(self, T_map_reference):
        self.T_map_reference = T_map_reference


def _scene_clouds(rng) -> list[Cloud]:
    """Three frames' clouds (camera frame) of a floor and a box face, 2 mm noise, 4 mm sampling."""
    clouds = []
    for k in range(3):
        u, v = np.meshgrid(np.arange(-0.6, 0.6, 0.004), np.arange(-0.4, 0.4, 0.004))
        floor = np.column_stack([u.ravel(), v.ravel(), np.full(u.size, 1.5)])
        face = np.column_stack([u.ravel() * 0.3, np.full(u.size, 0.2), 1.2 + v.ravel() * 0.3])
        p = np.vstack([floor, face]) + rng.normal(0, 0.002, (2 * u.size, 3))
        n = np.vstack([np.tile([0, 0, -1.0], (u.size, 1)), np.tile([0, -1.0, 0], (u.size, 1))])
        clouds.append(Cloud(p.astype(np.float32), n.astype(np.float32), np.ones(len(p), np.float32),
                            np.arange(len(p))))
    return clouds


def _fused_in_reference(T_map_b_map_a: np.ndarray, fixed: bool) -> np.ndarray:
    rng = np.random.default_rng(4)
    clouds = _scene_clouds(rng)
    T_map_a_camera = np.stack([geometry.make_T(Rotation.from_rotvec([0.02 * k, -0.01 * k, 0.03]).as_matrix(),
                                               [0.01 * k, 0.2, -0.1]) for k in range(3)])
    T_map_a_ref = geometry.make_T(Rotation.from_rotvec([0.1, 0.3, -0.2]).as_matrix(), [1.3, -0.7, 0.4])
    T_map = T_map_b_map_a @ T_map_a_camera
    T_map_ref = T_map_b_map_a @ T_map_a_ref
    view = _View(T_map_ref)
    cfg = FusionConfig(carve_max_frames=0)
    out = fusion_stage(view, T_map, np.ones(3, bool), cfg, None, lambda *a: None, dict(enumerate(clouds)),
                       grid_frame(view, ReferenceConfig(fixed_grid=fixed)))
    return geometry.transform_points(geometry.invert(T_map_ref), out.fused.points)


def test_sessions_fuse_alike_in_the_reference_frame():
    resolve = geometry.make_T(Rotation.from_euler("xyz", [3, -2, 17], degrees=True).as_matrix(), [0.31, -0.12, 0.05])
    a, b = _fused_in_reference(np.eye(4), True), _fused_in_reference(resolve, True)
    assert len(a) == len(b) and len(a) > 1000
    d = cKDTree(b).query(a)[0]
    assert np.percentile(d, 99) < 1e-4            # the same voxels: float rounding only
    # each fused on its own map frame's grid: the same surface sampled at other points
    a0, b0 = _fused_in_reference(np.eye(4), False), _fused_in_reference(resolve, False)
    assert np.median(cKDTree(b0).query(a0)[0]) > 1e-3


def test_no_reference_no_change():
    assert grid_frame(_View(None), ReferenceConfig()) is None
    assert grid_frame(_View(np.eye(4)), ReferenceConfig(fixed_grid=False)) is None
