"""map.ply: float32 with the fusion's per-voxel fields and a header; Open3D and trimesh read it."""
import numpy as np
import pytest

from pipelines.export.ply import export_ply, load_ply, map_vertices, write_map_ply
from pipelines.fusion import FusedMap
from scanmap import __version__
from scanmap.errors import ScanmapError


@pytest.fixture
def fused():
    rng = np.random.default_rng(3)
    n = 500
    normals = rng.normal(size=(n, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return FusedMap(points=rng.uniform(-3, 3, (n, 3)), normals=normals, weights=rng.uniform(0.1, 40, n),
                    counts=rng.integers(1, 300, n), frames=rng.integers(1, 60, n), voxel=0.01,
                    tentative=rng.random(n) < 0.1)


def test_map_ply_fields_and_header(tmp_path, fused):
    path = write_map_ply(tmp_path / "map.ply", fused, frame="floor")
    v, comments = load_ply(path)
    assert comments == {"scanmap": __version__, "content": "fused_map", "frame": "floor", "units": "m",
                        "voxel_size": "0.01"}
    assert v.dtype["x"] == np.float32 and v.dtype["observations"] == np.int32  # int: Open3D skips uint
    assert v.dtype.names == ("x", "y", "z", "nx", "ny", "nz", "weight", "observations", "frames_seen", "tentative")
    assert v.dtype.itemsize == 9 * 4 + 1  # 37 bytes a point (was 48: float64 x y z + normals only)
    np.testing.assert_allclose(np.stack([v["x"], v["y"], v["z"]], 1), fused.points, atol=1e-6)
    np.testing.assert_array_equal(v["frames_seen"], fused.frames)
    np.testing.assert_array_equal(v["observations"], fused.counts)
    np.testing.assert_allclose(v["weight"], fused.weights, rtol=1e-6)
    np.testing.assert_array_equal(v["tentative"].astype(bool), fused.tentative)
    assert not (tmp_path / "map.ply.tmp").exists()


def test_amplitude_is_written_when_the_map_has_one(tmp_path, fused):
    """The fusion's mean ToF amplitude per voxel (FusedMap.amplitude) is a float32 field that the PLY
    readers planners and viewers use pick up by name."""
    fused.amplitude = np.linspace(0, 1000, len(fused))
    v = map_vertices(fused)
    assert v.dtype.names[-2:] == ("amplitude", "tentative") and v.dtype["amplitude"] == np.float32
    np.testing.assert_allclose(v["amplitude"], fused.amplitude, rtol=1e-6)
    path = write_map_ply(tmp_path / "map.ply", fused)
    back, _ = load_ply(path)
    np.testing.assert_allclose(back["amplitude"], fused.amplitude, rtol=1e-6)
    o3d = pytest.importorskip("open3d")
    t = o3d.t.io.read_point_cloud(str(path))
    np.testing.assert_allclose(t.point["amplitude"].numpy().ravel(), fused.amplitude, rtol=1e-6)
    assert len(o3d.io.read_point_cloud(str(path)).points) == len(fused)   # the legacy reader skips it
    trimesh = pytest.importorskip("trimesh")
    raw = trimesh.load(str(path)).metadata["_ply_raw"]["vertex"]["data"]
    np.testing.assert_allclose(raw["amplitude"], fused.amplitude, rtol=1e-6)


def test_open3d_reads_points_and_normals(tmp_path, fused):
    o3d = pytest.importorskip("open3d")
    path = write_map_ply(tmp_path / "map.ply", fused)
    pc = o3d.io.read_point_cloud(str(path))
    assert len(pc.points) == len(fused) and pc.has_normals()
    np.testing.assert_allclose(np.asarray(pc.points), fused.points, atol=1e-6)
    np.testing.assert_allclose(np.asarray(pc.normals), fused.normals, atol=1e-6)
    t = o3d.t.io.read_point_cloud(str(path))  # the tensor API keeps the extra fields
    assert t.point.positions.shape == (len(fused), 3)
    assert {"weight", "observations", "frames_seen", "tentative"} <= set(t.point)
    np.testing.assert_array_equal(t.point["frames_seen"].numpy().ravel(), fused.frames)


def test_trimesh_reads_the_fields(tmp_path, fused):
    trimesh = pytest.importorskip("trimesh")
    path = write_map_ply(tmp_path / "map.ply", fused)
    pc = trimesh.load(str(path))
    assert isinstance(pc, trimesh.PointCloud) and len(pc.vertices) == len(fused)
    np.testing.assert_allclose(pc.vertices, fused.points, atol=1e-6)
    raw = pc.metadata["_ply_raw"]["vertex"]["data"]
    np.testing.assert_array_equal(raw["frames_seen"], fused.frames)


def test_empty_map_and_truncated_file(tmp_path, fused):
    empty = fused.subset(np.zeros(len(fused), bool))
    v, _ = load_ply(write_map_ply(tmp_path / "empty.ply", empty))
    assert len(v) == 0
    data = export_ply(map_vertices(fused), {"frame": "map"})
    (tmp_path / "cut.ply").write_bytes(data[:-10])
    with pytest.raises(ScanmapError, match="truncated"):
        load_ply(tmp_path / "cut.ply")
