"""Unit behaviour of the stitching modules on exact synthetic geometry."""
import numpy as np
import pytest

from pipelines.stitching import binning, consistency
from pipelines.stitching.amplitude import amplitude_range, amplitude_to_u8
from pipelines.stitching.decompose import PairMatches, decompose, estimate_motion, fit_plane
from pipelines.stitching.homography import apply_homography, check_homography, estimate_homography
from pipelines.stitching.panorama import (alignment_residuals, chain_homographies, components,
                                          maximum_spanning_forest, render_panorama)
from pipelines.stitching.synthetic import look_at

K = np.array([[200.0, 0, 112], [0, 200.0, 86], [0, 0, 1]])
W, H = 224, 172


def rot(axis, deg):
    from scipy.spatial.transform import Rotation
    return Rotation.from_rotvec(np.radians(deg) * np.asarray(axis, float) / np.linalg.norm(axis)).as_matrix()


def angle_deg(Ra, Rb):
    return float(np.degrees(np.arccos(np.clip((np.trace(Ra.T @ Rb) - 1) / 2, -1, 1))))


def test_amplitude_percentile_scaling_masks_invalid():
    rng = np.random.default_rng(0)
    amp = rng.integers(100, 3000, (40, 50)).astype(np.uint16)
    amp[0, 0] = 65000                      # one hot pixel must not set the scale
    valid = np.ones_like(amp, bool)
    valid[:5] = False
    img, mask = amplitude_to_u8(amp, valid)
    assert img.dtype == np.uint8 and img.shape == amp.shape
    assert np.all(img[~valid] == 0) and not mask[:5].any()
    assert img[valid].max() == 255 and np.percentile(img[valid], 50) > 80
    lo, hi = amplitude_range([amp], [valid], 1, 99)
    assert 100 <= lo < hi < 3000
    img2, _ = amplitude_to_u8(amp, valid, clahe=True)
    assert img2.dtype == np.uint8 and np.all(img2[~valid] == 0)


@pytest.mark.parametrize("H_bad, why", [
    (np.diag([-1.0, 1.0, 1.0]), "mirrored"),
    (np.diag([1e-4, 1e-4, 1.0]), "singular"),
    (np.diag([3.0, 3.0, 1.0]), "scale"),
    (np.array([[1, 0, 0], [0, 1, 0], [0.004, 0, 1.0]]), "perspective"),
    (np.array([[1, 0, 0], [0, 1, 0], [np.nan, 0, 1.0]]), "not finite"),
])
def test_degenerate_homographies_rejected(H_bad, why):
    assert why in check_homography(H_bad, W, H)


def test_plausible_homography_accepted_and_estimated():
    Hm = np.array([[0.98, 0.05, 12.0], [-0.04, 1.01, -7.0], [1e-4, -5e-5, 1.0]])
    assert check_homography(Hm, W, H) == ""
    rng = np.random.default_rng(1)
    xy = rng.uniform([0, 0], [W, H], (150, 2))
    xy_j = apply_homography(Hm, xy) + rng.normal(0, 0.3, (150, 2))
    xy_j[:30] = rng.uniform([0, 0], [W, H], (30, 2))      # 20 % outliers
    res = estimate_homography(xy, xy_j, W, H)
    assert res.ok, res.reason
    assert res.n_inliers >= 110 and not res.inliers[:30].any()
    grid = np.array([[10, 10], [200, 20], [100, 150]], float)
    assert np.abs(apply_homography(res.H, grid) - apply_homography(Hm, grid)).max() < 1.0


def test_too_few_matches_rejected_with_reason():
    res = estimate_homography(np.zeros((5, 2)), np.zeros((5, 2)), W, H)
    assert not res.ok and "matches" in res.reason


def plane_pair(R, t, n=np.array([0.1, -0.2, 1.0]), d=2.0, count=200, seed=0):
    """Exact correspondences and depth maps of a plane n.X = d seen from camera i and camera j."""
    n = n / np.linalg.norm(n)
    rng = np.random.default_rng(seed)
    xy = rng.uniform([5, 5], [W - 5, H - 5], (count, 2))
    ray = np.stack([(xy[:, 0] - K[0, 2]) / K[0, 0], (xy[:, 1] - K[1, 2]) / K[1, 1], np.ones(count)], 1)
    X = ray * (d / (ray @ n))[:, None]
    Xj = X @ R.T + t
    xy_j = np.stack([K[0, 0] * Xj[:, 0] / Xj[:, 2] + K[0, 2], K[1, 1] * Xj[:, 1] / Xj[:, 2] + K[1, 2]], 1)
    # dense radial depth of the plane in camera i and j
    uu, vv = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    rays = np.stack([(uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], np.ones_like(uu)], -1)
    rays_u = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    depth_i = (d / (rays_u @ n)).astype(np.float32)
    n_j, d_j = R @ n, d + (R @ n) @ t
    depth_j = (d_j / (rays_u @ n_j)).astype(np.float32)
    return xy, xy_j, depth_i, depth_j, n


def test_decomposition_of_a_plane_recovers_R_t_n():
    R = rot([0.2, 1.0, 0.1], 6.0)
    t = np.array([0.15, -0.03, 0.05])
    xy, xy_j, depth_i, depth_j, n = plane_pair(R, t)
    res = estimate_homography(xy, xy_j, W, H, threshold_px=1.0)
    assert res.ok
    cands, visible = decompose(res.H, K, xy, xy_j)
    assert len(cands) == 4 and visible
    best = min(range(4), key=lambda k: angle_deg(cands[k].R, R))
    assert angle_deg(cands[best].R, R) < 0.05
    m = estimate_motion(res.H, PairMatches(xy, xy_j, res.inliers, depth_i, depth_j), K, (W, H))
    assert m.ok, m.reason
    assert angle_deg(m.R_decomp, R) < 0.05 and angle_deg(m.R, R) < 0.05
    assert np.linalg.norm(m.t_m - t) < 0.002                       # metric: scaled by the ToF plane distance
    assert np.degrees(np.arccos(np.clip(m.n @ n, -1, 1))) < 0.5    # n in camera i, n.X = d > 0
    assert m.choice in ("depth-reprojection", "single", "depth-normal", "tracker")


def test_without_depth_the_tracker_breaks_the_tie():
    R = rot([0.0, 1.0, 0.0], 8.0)
    t = np.array([0.2, 0.0, 0.02])
    xy, xy_j, *_ = plane_pair(R, t)
    res = estimate_homography(xy, xy_j, W, H, threshold_px=1.0)
    m = estimate_motion(res.H, PairMatches(xy, xy_j, res.inliers), K, (W, H), R_prior=R)
    assert m.R is not None and m.t_m is None
    assert angle_deg(m.R, R) < 0.1


def test_fit_plane_finds_dominant_plane():
    rng = np.random.default_rng(3)
    P = np.c_[rng.uniform(-1, 1, (200, 2)), np.full(200, 2.0)] + rng.normal(0, 0.002, (200, 3))
    Q = rng.uniform(-1, 1, (60, 3)) + [0, 0, 1.2]
    normal, d, inl = fit_plane(np.vstack([P, Q]))
    assert abs(abs(normal[2]) - 1) < 1e-3 and abs(d - 2.0) < 0.01
    assert inl[:200].mean() > 0.95 and inl[200:].mean() < 0.2


def test_maximum_spanning_forest_and_components():
    edges = {(0, 1): 50, (1, 2): 10, (0, 2): 40, (3, 4): 5}
    tree = maximum_spanning_forest([0, 1, 2, 3, 4, 5], edges)
    assert set(tree) == {(0, 1), (0, 2), (3, 4)}
    comps = components([0, 1, 2, 3, 4, 5], tree)
    assert sorted(map(sorted, comps)) == [[0, 1, 2], [3, 4], [5]]


def test_chained_homographies_and_feathered_canvas():
    T = lambda dx: np.array([[1, 0, dx], [0, 1, 0], [0, 0, 1.0]])
    H_pairs = {(0, 1): T(-60.0), (1, 2): T(-60.0)}           # pixels of i -> pixels of j
    H_ref = chain_homographies(1, [(0, 1), (1, 2)], H_pairs)
    assert np.allclose(H_ref[0], T(-60)) and np.allclose(H_ref[2], T(60))
    img = np.tile(np.linspace(0, 255, 160).astype(np.uint8), (100, 1))
    ims = {0: img[:, 0:100].copy(), 1: img[:, 60:160].copy(), 2: np.zeros((100, 100), np.uint8)}
    masks = {k: np.ones((100, 100), bool) for k in ims}
    res = alignment_residuals(H_ref, {(0, 1): T(-60.0)}, 100, 100)
    assert res[(0, 1)] < 1e-6
    pano = render_panorama(ims, masks, H_ref, 1)
    assert pano.image.shape == (100, 220) and pano.mask.all()
    # frames 0 and 1 agree (canvas x = image x): the blend reproduces the content up to where frame 2 starts
    assert np.abs(pano.image[50, 5:118].astype(int) - img[50, 5:118].astype(int)).max() <= 2


def test_panorama_leaves_out_degenerate_chain():
    Hbad = np.array([[1, 0, 0], [0, 1, 0], [0.03, 0, 1.0]])
    ims = {0: np.full((50, 60), 100, np.uint8), 1: np.full((50, 60), 100, np.uint8)}
    masks = {k: np.ones((50, 60), bool) for k in ims}
    pano = render_panorama(ims, masks, {0: np.eye(3), 1: Hbad}, 0)
    assert pano.members == [0] and 1 in pano.dropped


def test_coordinate_binning_is_the_original_rule():
    T = np.repeat(np.eye(4)[None], 7, 0)
    T[:, 0, 3] = [0.0, 0.05, 0.09, 0.12, 0.2, 0.21, 0.5]
    valid = np.ones(7, bool)
    valid[5] = False
    groups = binning.bin_by_coordinate(T, valid, axis="x", tolerance=0.1)
    assert groups == [[0, 1, 2], [3, 4], [6]]


def test_view_binning_uses_position_and_direction():
    eye = np.array([0.0, 0.0, 1.0])
    Ts = [look_at(eye, [0, 2, 1]), look_at(eye + [0.05, 0, 0], [0, 2, 1]),
          look_at(eye, [2, 0.3, 1]),            # same place, looking 80 degrees away: no overlap
          look_at(eye + [0.02, 0, 0], [1.9, 0.4, 1])]
    Ts = np.array(Ts)
    ov = binning.predicted_overlap(Ts[0], Ts, K, W, H, 2.0)
    assert ov[0] == pytest.approx(1.0) and ov[1] > 0.8 and ov[2] == 0.0
    groups = binning.bin_by_view(Ts, np.ones(4, bool), K, W, H, 2.0, min_overlap=0.5)
    assert groups == [[0, 1], [2, 3]]
    # coordinate binning on x alone would lump the two viewing directions together
    assert binning.bin_by_coordinate(Ts, np.ones(4, bool), axis="x", tolerance=0.1) == [[0, 1, 2, 3]]


def test_overlap_matrix_is_a_call_per_camera():
    rng = np.random.default_rng(4)
    eyes = rng.normal(0, 0.2, (7, 3)) + [0, 0, 1]
    Ts = np.array([look_at(e, [rng.normal(0, 0.5), 2, 1 + rng.normal(0, 0.3)]) for e in eyes])
    d = rng.uniform(1.0, 3.0, 7)
    m = binning.overlap_matrix(Ts[:3], d[:3], Ts, d, K, W, H)
    assert m.shape == (3, 7)
    for i in range(3):
        assert np.array_equal(m[i], binning.predicted_overlap(Ts[i], Ts, K, W, H, d[i], d))
    assert m[0, 0] == pytest.approx(1.0) and 0 < m.min()


def test_consistency_flags_only_real_disagreement():
    T = np.eye(4)
    T[:3, 3] = [0.1, 0, 0]
    rot_d, tr_mm = consistency.pair_consistency(np.eye(3), np.array([0.1, 0.0, 0.02]), T)
    assert rot_d == pytest.approx(0.0, abs=1e-6) and tr_mm == pytest.approx(20.0)
    assert consistency.is_flagged(0.1, 20.0, 0.05, 2.0, 1.0, 8.0, 3.5)
    assert not consistency.is_flagged(0.1, 20.0, 0.05, 8.0, 1.0, 8.0, 3.5)   # weak pair: 20 mm is within 3.5 sigma
    assert not consistency.is_flagged(0.2, 4.0, 0.05, 1.0, 1.0, 8.0, 3.5)
    assert consistency.is_flagged(2.0, float("nan"), float("nan"), float("nan"), 1.0, 8.0, 3.5)


def test_unrelated_images_are_not_stitched():
    """Two different textures: whatever the ratio test lets through must not become a homography."""
    from pipelines.stitching.features import detect_features, match_features
    from pipelines.stitching.synthetic import make_texture
    a = (make_texture(256, seed=1) * 255).astype(np.uint8)
    b = (make_texture(256, seed=2) * 255).astype(np.uint8)
    fa, fb = detect_features(a), detect_features(b)
    assert len(fa) > 100 and len(fb) > 100
    mm = match_features(fa, fb)
    res = estimate_homography(fa.xy[mm[:, 0]], fb.xy[mm[:, 1]], 256, 256, min_inliers=15)
    assert not res.ok


def test_backproject_windows_at_the_image_border_and_invalid_depth():
    """The 3x3 windows read at the matches equal the zero-padded whole image's (invalid and non-finite
    depth count as 0; a window over the border sees 0): a flat patch passes, edges and holes fail."""
    from pipelines.stitching.decompose import backproject
    rng = np.random.default_rng(2)
    h, w = 60, 80
    d = (2 + np.add.outer(np.linspace(0, 0.2, h), np.linspace(0, 0.1, w)) + rng.normal(0, 0.001, (h, w))).astype(np.float32)
    d[rng.random((h, w)) < 0.03] = np.nan
    d[rng.random((h, w)) < 0.03] = 0
    d[20:30, 40:50] = 1.0                                        # a depth edge around it
    xy = np.vstack([rng.uniform(-1.5, w + 0.5, (500, 2)), [[0, 0], [w - 1, h - 1], [45, 25], [39.6, 25]]])
    K = np.array([[60.0, 0, w / 2], [0, 60.0, h / 2], [0, 0, 1]])
    X, ok = backproject(xy, d, K)
    pad = np.pad(np.where(np.isfinite(d), d, 0).astype(np.float64), 1)
    u = np.clip(np.round(xy[:, 0]).astype(int), 0, w - 1)
    v = np.clip(np.round(xy[:, 1]).astype(int), 0, h - 1)
    win = np.stack([pad[v + a, u + b] for a in range(3) for b in range(3)], axis=1)
    z = win[:, 4]
    want = (z > 0) & np.all(win > 0, axis=1) & (win.max(axis=1) - win.min(axis=1) <= 0.03 * np.maximum(z, 1e-9))
    assert np.array_equal(ok, want) and 0.3 < ok.mean() < 0.95
    assert ok[-2] and not ok[-1] and not ok[0]                   # inside the patch, on its edge, at the corner
    assert np.array_equal(X[:, 2] > 0, z > 0) and np.allclose(np.linalg.norm(X[ok], axis=1), z[ok])


def test_features_on_a_resized_image_are_in_full_size_pixels():
    """feature_scale < 1: SIFT on the smaller image, keypoints mapped back onto the full image's pixels
    (they land on the full-size keypoints of the same blobs)."""
    import cv2

    from pipelines.stitching.features import detect_features
    rng = np.random.default_rng(4)
    img = np.zeros((240, 320), np.uint8)
    for x, y, r in zip(rng.uniform(20, 300, 60), rng.uniform(20, 220, 60), rng.uniform(3, 7, 60)):
        cv2.circle(img, (int(x), int(y)), int(r), int(rng.uniform(120, 255)), -1)
    img = cv2.GaussianBlur(img, (0, 0), 1.0)
    full = detect_features(img, np.ones(img.shape, bool))
    half = detect_features(img, np.ones(img.shape, bool), scale=0.5)
    assert 20 < len(half) < len(full)
    d = np.linalg.norm(half.xy[:, None] - full.xy[None], axis=2).min(axis=1)
    assert np.median(d) < 0.5 and half.xy.max(axis=0).tolist() < [320, 240]
    # no offset and no scale error: SIFT's own quarter-pixel shift and each axis's rounded size taken
    # into account (was +0.25 px at 0.5 and up to 0.7 px at a 640-wide image's edge)
    for s in (0.5, 0.6, 0.7):
        small = detect_features(img, np.ones(img.shape, bool), scale=s)
        off = small.xy[:, None] - full.xy[None]
        near = np.linalg.norm(off, axis=2).argmin(axis=1)
        off = off[np.arange(len(near)), near]
        off = off[np.linalg.norm(off, axis=1) < 1.5]
        assert len(off) > 100 and np.all(np.abs(off.mean(axis=0)) < 0.06), (s, off.mean(axis=0))


def test_sift_sees_at_most_feature_max_pixels():
    """A ToF camera's image is detected on at full size; a 640 x 480 one is resized to the pixel cap
    (its aspect kept), and the cap never raises an explicit feature_scale."""
    from pipelines.stitching.run import feature_scale
    from scanmap.config import StitchConfig
    cfg = StitchConfig()
    assert feature_scale(352, 264, cfg) == feature_scale(176, 132, cfg) == 1.0
    s = feature_scale(640, 480, cfg)
    assert abs(640 * s * 480 * s - cfg.feature_max_pixels) < 1 and s < 0.6
    assert feature_scale(640, 480, StitchConfig(feature_max_pixels=0)) == 1.0
    assert feature_scale(352, 264, StitchConfig(feature_scale=0.5)) == 0.5
    assert feature_scale(640, 480, StitchConfig(feature_scale=0.3)) == 0.3


def test_a_frame_warped_into_its_canvas_box_misses_nothing():
    """render_panorama warps each frame into _canvas_box only: every canvas pixel the whole-canvas warp
    reaches lies inside it (rotations, perspective, frames partly off the canvas)."""
    import cv2

    from pipelines.stitching.panorama import _canvas_box
    rng = np.random.default_rng(6)
    h, w, cw, ch = 30, 40, 160, 120
    ones = np.ones((h, w), np.float32)
    for _ in range(20):
        a = rng.uniform(-0.5, 0.5)
        H = np.array([[np.cos(a), -np.sin(a), rng.uniform(-30, 140)], [np.sin(a), np.cos(a), rng.uniform(-20, 100)],
                      [rng.uniform(-2e-3, 2e-3), rng.uniform(-2e-3, 2e-3), 1.0]])
        full = cv2.warpPerspective(ones, H, (cw, ch), flags=cv2.INTER_LINEAR)
        x0, y0, x1, y1 = _canvas_box(H, w, h, cw, ch)
        inside = np.zeros((ch, cw), bool)
        inside[y0:y1, x0:x1] = True
        assert not np.any(full[~inside]), H
        if full.any():
            part = cv2.warpPerspective(ones, np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1.0]]) @ H, (x1 - x0, y1 - y0),
                                       flags=cv2.INTER_LINEAR)
            assert np.array_equal(part, full[y0:y1, x0:x1])


def test_frames_adding_view_keeps_each_view_once():
    # a camera panning 1 deg a frame (FOV ~59 deg: ~1.7 % new view a frame), frame 5 without a pose
    n = 40
    T = np.repeat(np.eye(4)[None], n, axis=0)
    for k in range(n):
        T[k, :3, :3] = rot([0, 1, 0], k)
    valid = np.ones(n, bool)
    valid[5] = False
    depth = np.full(n, 2.0)
    assert binning.frames_adding_view(T, valid, K, W, H, depth, 0.0).all()
    keep = binning.frames_adding_view(T, valid, K, W, H, depth, 0.1)
    assert keep[0] and keep[5]                    # the first frame, and a frame no pose can judge
    kept = [k for k in np.flatnonzero(keep) if valid[k]]
    assert 4 <= len(kept) <= 10                   # every ~6th frame (10 % of 59 deg)
    new = lambda a, b: 1 - binning.predicted_overlap(T[a], T[b], K, W, H, 2.0, grid=41)[0]
    for a, b in zip(kept, kept[1:]):
        assert new(a, b) >= 0.1                   # each kept frame adds view ...
        assert all(new(a, k) < 0.1 for k in range(a + 1, b) if valid[k])   # ... the dropped ones did not


def _shifted_pairs(x_of: dict, pairs: dict):
    """PairResults of frames placed at x_of {frame: px}: pairs {(i, j): (inliers, error px)}, each a
    translation that maps i's pixels to j's, off by its error."""
    from pipelines.stitching.homography import HomographyResult
    from pipelines.stitching.run import PairResult
    out = []
    for (i, j), (n, err) in pairs.items():
        H = np.eye(3)
        H[0, 2] = x_of[i] - x_of[j] + err
        out.append(PairResult(i, j, HomographyResult(H, np.ones(n, bool), n)))
    return out


def test_a_frame_dropped_before_the_culprit_of_its_misalignment_is_taken_back():
    # frame 2 alone links {0, 1} to {3, 4, 5}; frame 6 disagrees with 2 by 10 px and with 0 by 8 px.
    # 2 and 6 tie as worst and 2 goes first: the rule of dropping the worst frame of the moment cut the
    # group {3, 4, 5} off (two panoramas, and 2 with 6 in a third); once 6 has gone, 2 agrees again
    from pipelines.stitching.run import View, _panoramas_of
    from scanmap.config import StitchConfig
    rng = np.random.default_rng(0)
    x_of = {k: 10.0 * k for k in range(6)} | {6: 15.0}
    pairs = _shifted_pairs(x_of, {(0, 1): (100, 0), (1, 2): (100, 0), (0, 2): (50, 0), (2, 3): (100, 0),
                                  (3, 4): (100, 0), (4, 5): (100, 0), (3, 5): (50, 0), (1, 6): (200, 0),
                                  (2, 6): (30, 10.0), (0, 6): (30, 8.0)})
    views = {k: View(k, None, rng.uniform(100, 200, (100, 100)).astype(np.float32), np.ones((100, 100), bool), None)
             for k in x_of}
    panos, left = _panoramas_of([2, 6, 0, 1, 3, 4, 5], pairs, views, StitchConfig(max_misalignment_px=4.0))
    assert [sorted(p.members) for p in panos] == [[0, 1, 2, 3, 4, 5]]
    assert set(left) == {6} and "misaligned" in left[6]
