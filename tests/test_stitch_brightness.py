"""Stitching when the brightness changes: per-frame feature scaling, gain-compensated panoramas."""
import json

import numpy as np
import pytest

from pipelines.stitching.amplitude import feature_image
from pipelines.stitching.gain import overlap_log_ratio, solve_gains
from pipelines.stitching.run import run_stitching, write_outputs
from pipelines.stitching.synthetic import sweep_poses, write_synthetic_session
from scanmap.config import StitchConfig
from scanmap.session import open_session

SMALL = dict(width=160, height=120, f=140.0)
EXPOSURES = np.array([1.0, 8.0, 0.5, 2.0, 0.25, 1.5, 4.0])


def _brightness_span(session) -> float:
    """The brightest frame's 99th percentile of valid amplitude over the darkest frame's 1st."""
    pct = np.array([np.percentile(f.amplitude[f.valid & (f.amplitude > 0)], [1, 99]) for f in session.iter_frames()])
    return pct[:, 1].max() / pct[:, 0].min()


@pytest.mark.parametrize("scaling", ["frame", "log"])
def test_feature_image_does_not_depend_on_exposure(scaling):
    rng = np.random.default_rng(0)
    amp = rng.uniform(50, 3000, (60, 80))
    valid = np.ones(amp.shape, bool)
    valid[:4] = False
    a = feature_image(amp, valid, scaling=scaling)
    b = feature_image(amp * 4.0, valid, scaling=scaling)
    assert a.dtype == np.uint8 and np.all(a[~valid] == 0)
    assert np.abs(a.astype(int) - b.astype(int)).max() <= 1
    assert np.percentile(a[valid], 95) - np.percentile(a[valid], 5) > 150     # uses the 8 bits


def test_solve_gains_recovers_exposures():
    true = {0: 1.0, 1: 4.0, 2: 0.5, 3: 2.0}
    # log(amp_a / amp_b) = log(e_a / e_b), with one bad overlap measurement that the others outvote
    ratios = {(a, b): (np.log(true[a] / true[b]), 1000) for a in true for b in true if a < b}
    ratios[(0, 3)] = (np.log(true[0] / true[3]) + 0.3, 50)
    g = solve_gains(list(true), ratios)
    prod = np.array([g[k] * true[k] for k in true])
    assert np.ptp(np.log(prod)) < 0.05
    assert abs(np.mean(np.log(list(g.values())))) < 1e-9           # geometric mean 1
    assert solve_gains([5], {}) == {5: 1.0}


def test_overlap_log_ratio_of_a_shifted_copy():
    rng = np.random.default_rng(1)
    a = rng.uniform(100, 1000, (50, 60))
    b = np.zeros_like(a)
    b[:, :-5] = a[:, 5:] * 3.0                        # b(x) = 3 a(x + 5): H maps a's x to x - 5 in b
    H = np.array([[1.0, 0, -5], [0, 1, 0], [0, 0, 1]])
    r, n = overlap_log_ratio(a, np.ones(a.shape, bool), b, b > 0, H, stride=1)
    assert n > 2000 and abs(r - np.log(1 / 3.0)) < 1e-6


@pytest.fixture(scope="module")
def bright_session(tmp_path_factory):
    """7 frames of a pan, amplitude falling with range squared and an exposure jumping by up to 32x."""
    p = tmp_path_factory.mktemp("bright") / "session"
    write_synthetic_session(p, sweep_poses(len(EXPOSURES), pan_m=0.5), exposures=EXPOSURES, falloff=True, **SMALL)
    return open_session(p)


@pytest.mark.parametrize("scaling", ["frame", "log"])
def test_session_spanning_more_than_100_to_1_stitches(bright_session, scaling, tmp_path):
    assert _brightness_span(bright_session) > 100
    res = run_stitching(bright_session, StitchConfig(feature_scaling=scaling, merge_groups=False))
    n = len(bright_session.frames)
    accepted = {(p.i, p.j) for p in res.pairs}
    assert all((k, k + 1) in accepted for k in range(n - 1)), sorted(accepted)
    assert np.median([p.rotation_deg for p in res.pairs]) < 0.5
    (pano,) = [p for g in res.groups for p in g.panoramas]
    assert sorted(pano.members) == list(range(n))
    # gains undo the exposure (up to the range change between views, a few per cent here)
    prod = np.log([pano.gains[k] * EXPOSURES[k] for k in range(n)])
    assert np.ptp(prod) < 0.25, pano.gains
    d = json.loads(write_outputs(res, tmp_path).read_text())
    assert len(d["groups"][0]["panoramas"][0]["gains"]) == n


def _seam_step(res, session, cfg) -> float:
    """Median absolute grey-level step across the panorama's seams: each frame's warped display image
    against the blended panorama where that frame overlaps another."""
    import cv2
    from pipelines.stitching.run import _display_images, _prepare, _Undistorter
    (pano,) = [p for g in res.groups for p in g.panoramas]
    views = _prepare(session, list(range(len(session.frames))), _Undistorter(session.camera), cfg)
    H_all = {(p.i, p.j): p.hom.H for p in res.pairs}
    images, _ = _display_images(pano.members, H_all, views, cfg)
    h, w = pano.image.shape
    warped = {k: cv2.warpPerspective(images[k], pano.H_canvas[k], (w, h)) for k in pano.members}
    valid = {k: cv2.warpPerspective(views[k].mask.astype(np.uint8), pano.H_canvas[k], (w, h),
                                    flags=cv2.INTER_NEAREST) > 0 for k in pano.members}
    steps = []
    for a in pano.members:
        for b in pano.members:
            if a < b:
                both = valid[a] & valid[b]
                if both.sum() > 500:
                    steps.append(np.median(np.abs(warped[a][both] - warped[b][both])))
    return float(np.median(steps))


def test_gain_compensation_removes_the_seams(bright_session):
    on = StitchConfig(merge_groups=False)
    off = StitchConfig(merge_groups=False, gain_compensation=False)
    step_on = _seam_step(run_stitching(bright_session, on), bright_session, on)
    step_off = _seam_step(run_stitching(bright_session, off), bright_session, off)
    assert step_on < 6 and step_off > 4 * step_on, (step_on, step_off)


def test_frames_without_pose_are_grouped_by_time():
    from pipelines.stitching.binning import group_by_time
    groups = [[0, 1, 2], [3, 4], [9]]
    new = group_by_time(np.array([5, 10, 11, 12, 13, 14, 20]), groups, max_group_size=3)
    assert groups[1] == [3, 4, 5]                    # a lone frame joins its neighbour in time
    assert new == [[10, 11, 12], [13, 14], [20]]     # runs by time, split at the group size
    assert group_by_time(np.array([4, 6, 8]), [[0, 2]], 12, step=2) == [[4, 6, 8]]
