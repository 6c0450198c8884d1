"""The simulator's brightness: amplitude ~ 1/range^2, per-frame exposure changes, close passes."""
import numpy as np
import pytest

from devices.simulator.path import look_rotation
from devices.simulator.scenes import make_scene
from devices.simulator.tof import exposure_schedule, o3d301_camera, render_frame
from scanmap import geometry
from scanmap.config import load_config
from scanmap.errors import ScanmapError

pytest.importorskip("open3d")


@pytest.fixture(scope="module")
def setup():
    sc = make_scene(4)
    return sc, sc.raycasting_scene(), o3d301_camera()


def _look(p, target=(0.0, 0.0, 0.5)):
    p = np.asarray(p, float)
    return geometry.make_T(look_rotation((np.asarray(target) - p)[None])[0], p)


def test_amplitude_falls_with_the_square_of_the_range(setup):
    sc, rc, cam = setup
    T = _look([sc.obstacle_radius + 1.3, 0.3, 1.4], (0.5, 0.2, 0.0))
    fr = render_frame(rc, sc, cam, T, np.random.default_rng(0))
    floor = fr.valid & (fr.label == 0) & ~fr.flying
    hit = fr.hit_world[floor].astype(float)
    ray = hit - T[:3, 3]
    r = np.linalg.norm(ray, axis=1)
    cos = np.abs(ray[:, 2]) / r
    # amplitude * r^2 / (reflectivity * cos incidence) is the same everywhere on the floor
    k = fr.amplitude[floor] * r ** 2 / (sc.reflectivity(hit, np.zeros(len(hit), int)) * cos)
    near, far = r < np.percentile(r, 25), r > np.percentile(r, 75)
    assert np.percentile(r[far], 50) > 1.5 * np.percentile(r[near], 50)
    assert np.median(k[far]) / np.median(k[near]) == pytest.approx(1.0, abs=0.08)


def test_exposure_scales_amplitude_and_saturates(setup):
    sc, rc, cam = setup
    T = _look([sc.obstacle_radius + 1.3, 0.3, 1.4])
    a = render_frame(rc, sc, cam, T, np.random.default_rng(1))
    b = render_frame(rc, sc, cam, T, np.random.default_rng(1), exposure=3.0)
    both = a.valid & b.valid & (a.amplitude > 200)
    assert np.median(b.amplitude[both] / a.amplitude[both]) == pytest.approx(3.0, rel=0.03)
    # weak returns that were invalid become valid with a longer exposure
    assert b.valid.sum() >= a.valid.sum()
    # far too much light saturates the 16-bit pixel: invalid, as a real ToF camera reports it
    c = render_frame(rc, sc, cam, T, np.random.default_rng(1), exposure=1000.0)
    assert c.valid.sum() < 0.5 * a.valid.sum() and c.amplitude[c.valid].max() < 65535


def test_exposure_schedule_stays_within_the_factor():
    e = exposure_schedule(500, 4.0, np.random.default_rng(3))
    assert e.shape == (500,) and e.max() / e.min() <= 4.0 + 1e-9 and e.max() / e.min() > 3.0
    assert np.count_nonzero(np.diff(e)) < 250            # held for a while, not new every frame
    assert np.all(exposure_schedule(10, 1.0, np.random.default_rng(0)) == 1.0)
    with pytest.raises(ScanmapError):
        exposure_schedule(10, 0.5, np.random.default_rng(0))


def test_defaults_leave_the_simulation_unchanged():
    from devices.simulator.scan import make_rig
    cfg = load_config(None, {"simulator": {"seed": 5, "frames": 12}}).simulator
    rig = make_rig(cfg)
    assert rig.exposure is None and type(rig.path).__name__ == "CameraPath"
    with pytest.raises(ScanmapError, match="exposure change"):
        make_rig(load_config(None, {"simulator": {"seed": 5, "frames": 12, "exposure_change": 9.0}}).simulator)


def test_close_passes_bring_the_camera_near_and_stay_smooth():
    from devices.simulator.close_pass import CLEARANCE_M, _clearance, _nearest_seen
    from devices.simulator.scan import make_rig
    cfg = load_config(None, {"simulator": {"seed": 11, "frames": 60, "close_passes": 2,
                                           "exposure_change": 4.0}}).simulator
    rig = make_rig(cfg)
    assert len(rig.path.passes) == 2 and rig.exposure.max() / rig.exposure.min() <= 4.0
    rc = rig.scene.raycasting_scene()
    T = rig.path.poses(np.array([p.t_mid for p in rig.path.passes]))
    near = [_nearest_seen(rc, Tk, rig.camera) for Tk in T]
    base = [_nearest_seen(rc, Tk, rig.camera) for Tk in rig.path.base.poses(np.array([p.t_mid for p in rig.path.passes]))]
    assert min(near) < 0.7 and all(n < 0.7 * b for n, b in zip(near, base))
    assert all(_clearance(rc, Tk[:3, 3]) >= CLEARANCE_M for Tk in T)
    # hand-held: steps of at most 0.25 m between 5 Hz frames; the view direction is the walk's
    P, Pb = rig.path.poses(rig.t_exposure), rig.path.base.poses(rig.t_exposure)
    assert np.linalg.norm(np.diff(P[:, :3, 3], axis=0), axis=1).max() < 0.25
    assert np.allclose(P[:, :3, :3], Pb[:, :3, :3])
