import numpy as np
import pytest

from scanmap.camera import CameraModel, depth_to_points, fit_ray_table, project_points, radial_to_z, ray_directions
from scanmap.errors import SessionError

CAM = CameraModel(64, 48, 50.0, 52.0, 31.7, 24.2, (-0.2, 0.05, 0.001, -0.002, 0.0), depth="radial")


def test_rays_are_unit_and_reproject_to_their_pixels():
    rays = ray_directions(CAM)
    assert np.allclose(np.linalg.norm(rays, axis=-1), 1)
    uv, front = project_points(CAM, rays.reshape(-1, 3))
    v, u = np.mgrid[0:48, 0:64]
    assert front.all()
    assert np.abs(uv - np.stack([u.ravel(), v.ravel()], -1)).max() < 1e-3


def test_radial_and_z_depth_give_the_same_points():
    rng = np.random.default_rng(0)
    radial = rng.uniform(0.5, 3, (48, 64)).astype(np.float32)
    radial[5, 7] = 0
    radial[6, 8] = np.nan
    p_r, idx_r = depth_to_points(radial, CAM)
    z = radial_to_z(radial, CAM)
    cam_z = CameraModel(**{**CAM.to_dict(), "depth": "z"})
    p_z, idx_z = depth_to_points(z, cam_z)
    assert len(idx_r) == 48 * 64 - 2
    assert np.array_equal(idx_r, idx_z)
    assert np.allclose(p_r, p_z, atol=1e-5)


def test_mask_and_shape_checks():
    d = np.ones((48, 64), np.float32)
    m = np.zeros((48, 64), bool)
    m[:2] = True
    assert len(depth_to_points(d, CAM, m)[0]) == 128
    with pytest.raises(SessionError):
        depth_to_points(np.ones((10, 10)), CAM)
    with pytest.raises(SessionError):
        CameraModel(64, 48, -1, 50, 32, 24)
    with pytest.raises(SessionError):
        CameraModel(64, 48, 50, 50, 32, 24, depth="disparity")


def test_camera_dict_round_trip_ignores_unknown_keys():
    d = CAM.to_dict() | {"serial": "xyz"}
    assert CameraModel.from_dict(d) == CAM
    with pytest.raises(SessionError, match="fx"):
        CameraModel.from_dict({k: v for k, v in CAM.to_dict().items() if k != "fx"})


def _ifm_frames(shared_data):
    h5py = pytest.importorskip("h5py")
    with h5py.File(shared_data / "ifm" / "o3d303_3frames.h5", "r") as f:
        g = f["o3d3xx/camera"]
        names = sorted(g["depth"])
        depth = [g["depth"][n][()].astype(float) / 1000 for n in names]
        conf = [g["confidence"][n][()] for n in names]
        # ifm's legacy frame: x forward, y left, z up -> optical x right, y down, z forward
        xyz = [g["xyz"][n][()].astype(float) / 1000 for n in names]
    xyz = [np.stack([-a[..., 1], -a[..., 2], a[..., 0]], -1) for a in xyz]
    return depth, conf, xyz


def test_ifm_radial_distance_rebuilds_the_cameras_own_xyz(shared_data):
    depth, conf, xyz = _ifm_frames(shared_data)
    valid0 = (depth[0] > 0) & ((conf[0] & 1) == 0)
    rays, origin = fit_ray_table(xyz[0], depth[0], valid0)
    # the housing frame is a few millimetres from the optical centre
    assert 0.001 < np.linalg.norm(origin) < 0.03
    for k in (1, 2):
        ok = (depth[k] > 0) & ((conf[k] & 1) == 0) & valid0
        rebuilt = depth[k][..., None] * rays + origin
        err = np.linalg.norm(rebuilt[ok] - xyz[k][ok], axis=-1)
        # the camera's XYZ is quantised to 1 mm: rebuilding from radial distance must agree to that
        assert np.median(err) < 0.0008, np.median(err)
        assert np.percentile(err, 99) < 0.002
    # the rays fit a pinhole model with mild distortion: a 60 x 45 deg lens over 176 px
    u_c = np.nanmean(rays[..., 0] / rays[..., 2], axis=0)
    fx = 1 / np.nanmedian(np.diff(u_c[60:116]))
    assert 120 < fx < 170
