import numpy as np
import pytest

from devices.simulator.path import look_rotation
from devices.simulator.scenes import make_scene
from devices.simulator.tof import ToFNoise, o3d301_camera, render_frame
from scanmap import geometry
from scanmap.camera import depth_to_points

pytest.importorskip("open3d")


@pytest.fixture(scope="module")
def setup():
    sc = make_scene(4)
    rc = sc.raycasting_scene()
    cam = o3d301_camera()
    p = np.array([sc.obstacle_radius + 1.3, 0.3, 1.4])
    R = look_rotation((np.array([0.0, 0.0, 0.5]) - p)[None])[0]
    return sc, rc, cam, geometry.make_T(R, p)


def test_camera_model_is_o3d301_like():
    cam = o3d301_camera()
    assert (cam.width, cam.height, cam.depth, cam.depth_scale) == (352, 264, "radial", 0.001)
    hfov = 2 * np.degrees(np.arctan((cam.width / 2) / cam.fx))
    vfov = 2 * np.degrees(np.arctan((cam.height / 2) / cam.fy))
    assert hfov == pytest.approx(40, abs=0.01) and vfov == pytest.approx(30, abs=0.01)


def test_noise_free_depth_rebuilds_the_hit_points(setup):
    sc, rc, cam, T = setup
    quiet = ToFNoise(sigma_1m=0.0, sigma_min=0.0, amplitude_noise=0.0, flying_prob=0.0)
    fr = render_frame(rc, sc, cam, T, np.random.default_rng(0), quiet)
    assert 0.5 < fr.valid.mean() < 1.0
    p_cam, idx = depth_to_points(fr.depth_m.astype(np.float64), cam, fr.valid)
    p_world = geometry.transform_points(T, p_cam)
    hit = fr.hit_world.reshape(-1, 3)[idx]
    # float32 depth: sub-millimetre agreement with the ray-cast hits (the core's rays, our renderer)
    assert np.percentile(np.linalg.norm(p_world - hit, axis=1), 99) < 1e-3
    assert set(np.unique(fr.label[fr.valid])) <= {0} | {o.id for o in sc.obstacles}


def test_noise_grows_with_range_and_weak_returns(setup):
    sc, rc, cam, T = setup
    fr = render_frame(rc, sc, cam, T, np.random.default_rng(1), ToFNoise(flying_prob=0.0))
    ok = fr.valid
    r_true = np.linalg.norm(fr.hit_world - T[:3, 3], axis=2)
    err = (fr.depth_m - r_true)[ok]
    r = r_true[ok]
    amp = fr.amplitude[ok].astype(float)
    near, far = err[r < np.percentile(r, 25)], err[r > np.percentile(r, 75)]
    assert 0.002 < np.std(near) < np.std(far)
    strong, weak = err[amp > np.percentile(amp, 75)], err[amp < np.percentile(amp, 25)]
    assert np.std(weak) > 1.5 * np.std(strong)
    assert abs(np.mean(err)) < 0.002               # unbiased


def test_invalid_pixels_and_flying_pixels(setup):
    sc, rc, cam, T = setup
    fr = render_frame(rc, sc, cam, T, np.random.default_rng(2))
    assert np.all(fr.depth_m[~fr.valid] == 0)
    assert np.all((fr.confidence & 1).astype(bool) == ~fr.valid)
    assert fr.amplitude.dtype == np.uint16 and fr.confidence.dtype == np.uint8
    # grazing incidence is invalid: the far floor near the horizon has holes, the near floor has few
    floor = fr.label == 0
    rows = np.arange(cam.height)[:, None].repeat(cam.width, 1)
    bottom = floor & (rows > 0.8 * cam.height)
    assert fr.valid[bottom].mean() > 0.9
    # flying pixels sit between two surfaces: far from every surface but valid
    assert fr.flying.sum() > 50
    r_true = np.linalg.norm(fr.hit_world - T[:3, 3], axis=2)
    off = np.abs(fr.depth_m - r_true)
    assert np.median(off[fr.flying]) > 0.03 > np.median(off[fr.valid & ~fr.flying])


def test_multipath_lengthens_range_in_corners(setup):
    sc, rc, cam, T = setup
    quiet = ToFNoise(sigma_1m=0.0, sigma_min=0.0, amplitude_noise=0.0, flying_prob=0.0)
    fr = render_frame(rc, sc, cam, T, np.random.default_rng(0), quiet, sc.obstacle_raycasting_scene())
    r_true = np.linalg.norm(fr.hit_world - T[:3, 3], axis=2)
    err = (fr.depth_m - r_true)[fr.valid]
    z = fr.hit_world[..., 2][fr.valid]
    lab = fr.label[fr.valid]
    foot = (lab > 0) & (z < 0.03)                # obstacle surface just above the floor
    high = (lab > 0) & (z > 0.5)
    assert foot.sum() > 20 and high.sum() > 100
    assert err[foot].mean() > 0.005 and abs(err[high].mean()) < 0.0005
    assert np.all(err > -1e-3)                   # multipath only ever lengthens the range
