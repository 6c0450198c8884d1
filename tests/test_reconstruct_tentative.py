"""Tentative points (relaxed flying-pixel test) in fusion, and stray-point trimming of obstacle boxes."""
import numpy as np

from pipelines.fusion import VoxelFusion, denoise
from pipelines.obstacles.pieces import box_from
from scanmap.config import ObstaclesConfig


def _plane(n=400, z=0.0, seed=0):
    rng = np.random.default_rng(seed)
    p = np.c_[rng.uniform(0, 0.3, n), rng.uniform(0, 0.3, n), np.full(n, z)]
    return p, np.tile([0, 0, 1.0], (n, 1))


def test_tentative_voxels_need_frames_and_do_not_duplicate():
    f = VoxelFusion(0.015)
    strict, ns = _plane()
    tent, nt = _plane(seed=1)
    tent[:, 0] += 0.6                      # a surface only tentative points reach
    lone = np.array([[2.0, 2.0, 0.0]])     # seen by one frame only
    for k in range(3):
        p = np.r_[strict, tent, lone if k == 0 else np.empty((0, 3))]
        n = np.r_[ns, nt, np.array([[0, 0, 1.0]]) if k == 0 else np.empty((0, 3))]
        t = np.r_[np.zeros(len(strict), bool), np.ones(len(p) - len(strict), bool)]
        f.integrate(p, n, np.ones(len(p)), t)
    m = f.result(tentative_min_frames=3)
    assert m.tentative is not None
    assert np.all(m.points[m.tentative, 0] > 0.55)           # the tentative surface is in, flagged
    assert not np.any(np.all(np.isclose(m.points, lone), axis=1))   # one frame is not enough
    assert f.result(tentative_min_frames=4).tentative.sum() == 0
    # alone (no certain points around them to say where the surface is) they are dropped
    assert denoise(m, [0.04], 0.02, tentative_drop=0.01).tentative.sum() == 0


def test_tentative_points_stay_on_the_certain_surface_and_go_off_it():
    f = VoxelFusion(0.015)
    strict, ns = _plane(n=4000)
    on, n_on = _plane(n=400, seed=1)                 # tentative points extending the certain plane
    on[:, 0] = 0.3 + 0.04 * on[:, 0] / 0.3
    off, n_off = _plane(n=400, z=0.03, seed=2)       # ... and 3 cm above it (a veil)
    for k in range(3):
        p = np.r_[strict, on, off]
        n = np.r_[ns, n_on, n_off]
        t = np.r_[np.zeros(len(strict), bool), np.ones(len(on) + len(off), bool)]
        f.integrate(p, n, np.ones(len(p)), t)
    m = f.result(tentative_min_frames=3)
    assert m.tentative.sum() > 0
    out = denoise(m, [0.04], 0.02, tentative_drop=0.01)
    kept = out.points[out.tentative]
    assert len(kept) > 0 and np.all(np.abs(kept[:, 2]) < 0.01)


def test_strict_only_fusion_is_unchanged():
    p, n = _plane()
    a, b = VoxelFusion(0.015), VoxelFusion(0.015)
    a.integrate(p, n, np.ones(len(p)))
    b.integrate(p, n, np.ones(len(p)), np.zeros(len(p), bool))
    ma, mb = a.result(), b.result()
    assert np.allclose(ma.points, mb.points) and ma.tentative is None and mb.tentative is None


def test_trim_drops_stray_points_but_keeps_the_box():
    rng = np.random.default_rng(0)
    box = rng.uniform([0, 0, 0], [0.5, 0.4, 0.6], (3000, 3))
    stray = np.array([[0.75, 0.2, 0.3], [0.2, -0.25, 0.1], [0.7, 0.5, 0.2]])
    p = np.r_[box, stray]
    cfg = ObstaclesConfig(allow_oriented=False)
    size = box_from(p, cfg).size
    assert np.all(np.sort(size[:2]) < [0.45, 0.55])
    size0 = box_from(p, ObstaclesConfig(allow_oriented=False, trim_share=0.0, fringe_density=0.0)).size
    assert np.sort(size0[:2])[1] > 0.7


def test_bridge_closes_the_gap_between_leg_pieces_and_top():
    from pipelines.obstacles.boxes import Box
    from pipelines.obstacles.cover import bridge_gaps
    from scanmap.geometry import make_T

    def box(c, s, kind="yaw"):
        return Box(make_T(np.eye(3), np.array(c, float)), np.array(s, float), kind, np.zeros(0, int))

    top = box([0, 0, 0.72], [1.0, 0.8, 0.04])
    leg_lo = box([0.4, 0.3, 0.1], [0.05, 0.05, 0.2])
    leg_hi = box([0.4, 0.3, 0.4], [0.05, 0.05, 0.2])
    far = box([3.0, 0.0, 0.1], [0.05, 0.05, 0.2])      # nothing above it
    boxes = [top, leg_lo, leg_hi, far]
    bridge_gaps(boxes, ObstaclesConfig())
    assert np.isclose(boxes[1].z_range[1], 0.3)     # up to the next piece
    assert np.isclose(boxes[2].z_range[1], 0.70)    # up to the top's bottom
    assert np.isclose(boxes[3].size[2], 0.2) and np.isclose(boxes[0].size[2], 0.04)
