"""Clouds and fusion on synthetic frames and on the real Redwood frames."""
import numpy as np
import pytest

from pipelines.clouds import frame_to_cloud, flying_pixel_mask
from pipelines.fusion import VoxelFusion, denoise, fuse_clouds, key_centres, voxel_keys
from scanmap.camera import CameraModel
from scanmap.config import CloudConfig


def _camera(w=64, h=48, depth="z"):
    return CameraModel(width=w, height=h, fx=60.0, fy=60.0, cx=(w - 1) / 2, cy=(h - 1) / 2, depth=depth)


def test_flying_pixels_between_two_planes_are_removed():
    cam = _camera()
    depth = np.full((48, 64), 2.0, np.float32)
    depth[:, 32:] = 1.0                          # a step edge at column 32
    depth[:, 31] = 1.5                           # mixed pixels between the surfaces
    cloud = frame_to_cloud(depth, cam, CloudConfig())
    z = cloud.points[:, 2]
    assert not np.any((z > 1.1) & (z < 1.9)), "a flying pixel survived"
    assert len(cloud) > 0.8 * 48 * 62             # the real surfaces stay
    mask = flying_pixel_mask(depth, depth > 0, 0.015, 0.01, 4)
    assert not mask[:, 31].any() and mask[10:-10, 10].all()


def test_normals_face_the_camera_and_fit_a_tilted_plane():
    cam = _camera()
    v, u = np.mgrid[0:48, 0:64]
    x = (u - cam.cx) / cam.fx
    # plane z = 2 + 0.5 x_world: points (x z, y z, z) with z = 2 / (1 - 0.5 x)
    z = (2.0 / (1 - 0.5 * x)).astype(np.float32)
    cloud = frame_to_cloud(z, cam, CloudConfig(normal_smooth=0))
    n_true = np.array([-0.5, 0.0, 1.0]) / np.linalg.norm([-0.5, 0.0, 1.0])
    cos = np.abs(cloud.normals @ n_true)
    assert np.median(cos) > 0.999
    assert np.all(np.einsum("ij,ij->i", cloud.normals, cloud.points) < 0)


def test_range_limits_and_confidence_mask():
    cam = _camera()
    depth = np.full((48, 64), 1.0, np.float32)
    depth[:10] = 9.0                              # beyond max_range
    valid = np.ones((48, 64), bool)
    valid[:, :8] = False                          # confidence bit set
    cloud = frame_to_cloud(depth, cam, CloudConfig(max_range=5.0), valid)
    rows, cols = np.divmod(cloud.pixels, 64)
    assert rows.min() >= 10 and cols.min() >= 8


def test_voxel_keys_round_trip_and_fusion_averages():
    rng = np.random.default_rng(0)
    p = rng.uniform(-3, 3, (1000, 3))
    k = voxel_keys(p, 0.05)
    assert np.all(np.abs(key_centres(k, 0.05) - p) <= 0.025 + 1e-9)
    # two frames of the same noisy plane: positions average, normals average, frames counted
    f = VoxelFusion(0.1, buffer_points=10)        # tiny buffer: exercises the batched merge
    pts = np.column_stack([rng.uniform(0.01, 0.99, 20000), rng.uniform(0.01, 0.99, 20000), np.full(20000, 0.05)])
    for _ in range(2):
        f.integrate(pts + rng.normal(0, 0.002, pts.shape), np.tile([0, 0, 1.0], (20000, 1)))
    m = f.result()
    assert len(m) == 100 and np.all(m.frames == 2) and m.counts.sum() == 40000
    assert np.abs(m.points[:, 2] - 0.05).max() < 0.001
    np.testing.assert_allclose(m.normals, np.tile([0, 0, 1.0], (100, 1)), atol=1e-9)
    assert len(f.result(min_frames=3)) == 0


def test_fusion_matches_a_direct_computation():
    rng = np.random.default_rng(1)
    frames = [(rng.uniform(0, 0.5, (500, 3)), np.tile([1.0, 0, 0], (500, 1)), rng.uniform(0.5, 2, 500)) for _ in range(4)]
    m = fuse_clouds(frames, 0.1)
    P = np.concatenate([f[0] for f in frames])
    W = np.concatenate([f[2] for f in frames])
    k = voxel_keys(P, 0.1)
    one = k == k[0]
    c = (P[one] * W[one, None]).sum(0) / W[one].sum()
    assert np.min(np.linalg.norm(m.points - c, axis=1)) < 1e-9


def test_denoise_flattens_a_noisy_plane():
    rng = np.random.default_rng(2)
    f = VoxelFusion(0.015)
    pts = np.column_stack([rng.uniform(0, 1, 50000), rng.uniform(0, 1, 50000), 0.007 + rng.normal(0, 0.01, 50000)])
    f.integrate(pts, np.tile([0, 0, 1.0], (50000, 1)))
    raw = f.result()
    clean = denoise(raw, (0.04, 0.025), 0.02)
    assert np.median(np.abs(clean.points[:, 2] - 0.007)) < 0.3 * np.median(np.abs(raw.points[:, 2] - 0.007))


def test_redwood_frames_fuse_without_doubled_surfaces(shared_data):
    from scanmap.config import load_config
    from scanmap.session import open_session

    s = open_session(shared_data / "redwood")
    cfg = load_config()
    t, T, valid = s.camera_poses_prior()
    assert valid.all()
    f = VoxelFusion(0.01)
    per_frame = []
    for fr, Tw in zip(s.iter_frames(), T):
        c = frame_to_cloud(fr.depth_m, s.camera, cfg.clouds, fr.valid).transformed(Tw)
        assert len(c) > 100000
        per_frame.append(c.points[::50])
        f.integrate(c.points, c.normals, c.weights)
    m = f.result(min_frames=2)
    # every frame's surface lies on the fused map (a doubled surface would leave cm-scale gaps)
    from scipy.spatial import cKDTree

    tree = cKDTree(m.points)
    for p in per_frame:
        d, _ = tree.query(p, distance_upper_bound=0.1)
        assert np.median(d) < 0.01


def test_tsdf_mesh_is_not_empty_on_redwood(shared_data):
    from pipelines.fusion import tsdf_mesh
    from scanmap.session import open_session

    s = open_session(shared_data / "redwood")
    _, T, _ = s.camera_poses_prior()
    frames = [(fr.depth_m, Tw) for fr, Tw in zip(s.iter_frames(), T)]
    mesh = tsdf_mesh(frames, s.camera, voxel=0.02)
    assert len(mesh.triangles) > 5000 and len(mesh.vertices) > 3000
