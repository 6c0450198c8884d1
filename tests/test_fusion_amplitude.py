"""The fused map carries the mean ToF amplitude of its voxels, and map.ply writes it (issue 14)."""
import numpy as np

from pipelines.clouds import frame_to_cloud
from pipelines.export.ply import load_ply, write_map_ply
from pipelines.fusion import VoxelFusion
from scanmap.camera import CameraModel
from scanmap.config import CloudConfig


def test_voxels_average_their_points_amplitude():
    f = VoxelFusion(0.1)
    # two points in voxel A (amplitudes 100, 300), one in voxel B (50), over two frames
    f.integrate(np.array([[0.01, 0.01, 0.01], [0.51, 0.01, 0.01]]), np.tile([0.0, 0, 1], (2, 1)),
                np.array([1.0, 1.0]), amplitude=np.array([100.0, 50.0]))
    f.integrate(np.array([[0.02, 0.02, 0.02]]), np.array([[0.0, 0, 1]]), np.array([3.0]),
                amplitude=np.array([300.0]))
    m = f.result()
    order = np.argsort(m.points[:, 0])
    np.testing.assert_allclose(m.amplitude[order], [200.0, 50.0])    # a plain mean, not weighted
    assert list(m.frames[order]) == [2, 1]
    # subsets and the surface projection's moved copies keep it
    assert m.subset(m.points[:, 0] > 0.3).amplitude.tolist() == [50.0]
    assert m.moved(m.points + 1, m.normals).amplitude is m.amplitude


def test_frames_without_amplitude_give_none_and_tentative_voxels_keep_theirs():
    f = VoxelFusion(0.1)
    f.integrate(np.array([[0.01, 0.01, 0.01]]), np.array([[0.0, 0, 1]]))
    assert f.result().amplitude is None
    g = VoxelFusion(0.1)
    p = np.array([[0.01, 0.01, 0.01], [0.51, 0.01, 0.01]])
    for _ in range(2):
        g.integrate(p, np.tile([0.0, 0, 1], (2, 1)), np.ones(2), np.array([False, True]), np.array([10.0, 70.0]))
    m = g.result(tentative_min_frames=2)
    assert m.tentative.tolist() == [False, True]
    np.testing.assert_allclose(m.amplitude, [10.0, 70.0])
    # one frame without amplitude among frames with: its points do not dilute the mean, a voxel only
    # it reached has none (NaN)
    g.integrate(np.array([[0.01, 0.01, 0.01], [0.91, 0.01, 0.01]]), np.tile([0.0, 0, 1], (2, 1)))
    m = g.result(tentative_min_frames=2)
    order = np.argsort(m.points[:, 0])
    assert np.allclose(m.amplitude[order][:2], [10.0, 70.0]) and np.isnan(m.amplitude[order][2])


def test_map_ply_carries_the_amplitude_of_the_frames(tmp_path):
    cam = CameraModel(width=64, height=48, fx=60.0, fy=60.0, cx=31.5, cy=23.5, depth="z")
    depth = np.full((48, 64), 1.5, np.float32)
    amplitude = np.tile(np.arange(64, dtype=np.uint16) * 10 + 200, (48, 1))   # brighter to the right
    cloud = frame_to_cloud(depth, cam, CloudConfig(), amplitude=amplitude)
    np.testing.assert_array_equal(cloud.amplitude, amplitude.reshape(-1)[cloud.pixels])
    f = VoxelFusion(0.05)
    f.integrate(cloud.points, cloud.normals, cloud.weights, cloud.tentative, cloud.amplitude)
    m = f.result()
    v, _ = load_ply(write_map_ply(tmp_path / "map.ply", m))
    assert "amplitude" in v.dtype.names and len(v) == len(m)
    assert 200 <= v["amplitude"].min() and v["amplitude"].max() <= 830
    # the amplitude grows with x as the image does
    assert np.corrcoef(v["x"], v["amplitude"])[0, 1] > 0.95
