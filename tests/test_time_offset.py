"""Camera-to-tracker time offset: recovered from relative rotations; unobservable without rotation."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipelines.time_offset import fit_offset
from scanmap import geometry
from scanmap.session import PoseStream


def _stream(rate, turning=True, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(0, 20, 1 / rate)
    if turning:   # a hand-held camera: angular velocity changing over seconds (up to ~40 deg/s)
        ang = np.stack([0.3 * np.sin(2 * np.pi * t / f + rng.uniform(0, 6)) for f in (3.1, 4.3, 5.7)], axis=1)
    else:
        ang = np.zeros((len(t), 3))
    T = geometry.make_T(Rotation.from_rotvec(ang).as_matrix(), np.c_[0.2 * t, np.zeros((len(t), 2))])
    return PoseStream(t, T, np.ones(len(t), bool))


@pytest.mark.parametrize("offset_ms", [-80.0, -23.0, 37.0, 80.0])
def test_offset_recovered_from_relative_rotations(offset_ms):
    rng = np.random.default_rng(int(offset_ms) + 200)
    rate = float(rng.choice([30.0, 120.0, 250.0]))
    stream = _stream(rate, seed=int(offset_ms) + 207)
    R_tc = Rotation.from_euler("xyz", [90, 0, 30], degrees=True).as_matrix()
    t_f = np.arange(1.0, 19.0, 0.2)
    pairs = np.array([(i, i + k) for k in (1, 2) for i in range(len(t_f) - k)])
    # "registration": the true relative camera rotations (frames taken at stamp + offset), 0.05 deg noise
    T_true = stream.at(t_f + offset_ms / 1000)[0]
    Rc = T_true[:, :3, :3] @ R_tc
    R_meas = np.swapaxes(Rc[pairs[:, 0]], 1, 2) @ Rc[pairs[:, 1]]
    R_meas = Rotation.from_rotvec(rng.normal(0, np.radians(0.05), (len(pairs), 3))).as_matrix() @ R_meas
    R_meas[3] = Rotation.from_euler("z", 4, degrees=True).as_matrix() @ R_meas[3]     # a failed registration
    fit = fit_offset(stream, t_f[pairs[:, 0]], t_f[pairs[:, 1]], R_tc, R_meas)
    print(rate, offset_ms, 1000 * fit.offset_s, 1000 * fit.sigma_s, fit.halves_s)
    assert abs(fit.offset_s - offset_ms / 1000) < 0.003 and fit.sigma_s < 0.003
    assert not fit.keep[3]
    assert abs(fit.halves_s[0] - fit.halves_s[1]) < 0.005


def test_no_rotation_reveals_no_offset():
    stream = _stream(250.0, turning=False)
    t_f = np.arange(1.0, 19.0, 0.2)
    pairs = np.array([(i, i + 1) for i in range(len(t_f) - 1)])
    R_meas = np.tile(np.eye(3), (len(pairs), 1, 1))
    fit = fit_offset(stream, t_f[pairs[:, 0]], t_f[pairs[:, 1]], np.eye(3), R_meas)
    assert not np.isfinite(fit.sigma_s) or fit.sigma_s > 0.01


def _scene(rng, n=60000):
    """Points (n, 3) and normals of a cell: a floor, two walls and two boxes."""
    parts = [(np.c_[rng.uniform(-2, 2, (n, 2)), np.zeros(n)], [0, 0, 1]),
             (np.c_[np.full(n, 2.0), rng.uniform(-2, 2, n), rng.uniform(0, 2, n)], [-1, 0, 0]),
             (np.c_[rng.uniform(-2, 2, n), np.full(n, 2.0), rng.uniform(0, 2, n)], [0, -1, 0]),
             (np.c_[np.full(n // 4, 0.5), rng.uniform(0, 0.6, n // 4), rng.uniform(0, 0.8, n // 4)], [-1, 0, 0]),
             (np.c_[rng.uniform(0.5, 1.1, n // 4), np.zeros(n // 4), rng.uniform(0, 0.8, n // 4)], [0, -1, 0]),
             (np.c_[rng.uniform(0.5, 1.1, n // 4), rng.uniform(0, 0.6, n // 4), np.full(n // 4, 0.8)], [0, 0, 1])]
    return np.concatenate([p for p, _ in parts]), np.concatenate([np.tile(nr, (len(p), 1)) for p, nr in parts])


def _depth_session(offset_s, moving=True, seed=3, rate=120.0, rot_jitter_deg=0.0):
    """A hand-held-like walk through _scene (speed and turn rate changing over seconds), tracked at `rate`
    (0.3 mm position jitter, rot_jitter_deg white rotation jitter a sample), 5 frames a second whose clouds
    (2 mm noise) were taken at stamp + offset_s."""
    from types import SimpleNamespace

    from pipelines.registration import FrameCloud

    rng = np.random.default_rng(seed)
    t = np.arange(0, 10, 1 / rate)
    if moving:
        pos = np.c_[-0.8 + 0.3 * np.sin(t / 1.3), -0.8 + 0.25 * np.sin(t / 0.9 + 1), 1.2 + 0.1 * np.sin(t / 0.7)]
        ang = np.c_[0.15 * np.sin(t / 1.1), 0.1 * np.sin(t / 0.8 + 2), 0.4 * np.sin(t / 1.7)]
    else:
        pos, ang = np.tile([-0.8, -0.8, 1.2], (len(t), 1)), np.zeros((len(t), 3))
    # camera looks along +x+y and down: R_tracker_camera fixed, the tracker turning about it
    R_tc = Rotation.from_euler("zx", [-135, -120], degrees=True).as_matrix()
    T_true = geometry.make_T(Rotation.from_rotvec(ang).as_matrix(), pos)
    truth = PoseStream(t, T_true, np.ones(len(t), bool))
    T_jit = T_true.copy()
    T_jit[:, :3, 3] += rng.normal(0, 0.0003, (len(t), 3))     # a Lighthouse's jitter (a smooth stream reads as IMU)
    if rot_jitter_deg:
        T_jit[:, :3, :3] = T_jit[:, :3, :3] @ Rotation.from_rotvec(rng.normal(0, np.radians(rot_jitter_deg), (len(t), 3))).as_matrix()
    stream = PoseStream(t, T_jit, np.ones(len(t), bool))
    T_tc = geometry.make_T(R_tc, np.zeros(3))
    pts, nrm = _scene(rng)
    t_f = np.arange(1.0, 9.0, 0.2)
    clouds = []
    for T_wt in truth.at(t_f + offset_s)[0]:
        T_cw = geometry.invert(T_wt @ T_tc)
        p = pts @ T_cw[:3, :3].T + T_cw[:3, 3]
        keep = np.flatnonzero((p[:, 2] > 0.3) & (np.linalg.norm(p, axis=1) < 3.5))
        keep = rng.choice(keep, min(len(keep), 4000), replace=False)
        n = nrm[keep] @ T_cw[:3, :3].T
        clouds.append(FrameCloud(p[keep] + rng.normal(0, 0.002, (len(keep), 1)) * n, n))
    view = SimpleNamespace(poses=stream, frames=[SimpleNamespace(t=float(x)) for x in t_f], T_tracker_camera=T_tc)
    return view, clouds


@pytest.mark.parametrize("offset_ms", [-60.0, 35.0])
def test_offset_recovered_from_the_depth(offset_ms):
    """The depth's consistency of healthy frame pairs over the offset finds it (translation and rotation),
    without registering pairs."""
    from pipelines.poses import prior_poses
    from pipelines.time_offset import estimate_time_offset
    from scanmap.config import load_config

    view, clouds = _depth_session(offset_ms / 1000)
    cfg = load_config(None, {})
    out = estimate_time_offset(view, prior_poses(view, cfg.poses), clouds, cfg)
    print(offset_ms, out.to_dict())
    assert out.method == "depth" and out.status == "estimated, applied"
    assert abs(out.offset_s - offset_ms / 1000) < 0.003 and out.sigma_s < 0.005
    assert abs(out.halves_s[0] - out.halves_s[1]) < 0.005


@pytest.mark.parametrize("offset_ms", [88.0, -95.0])
def test_an_offset_near_the_end_of_the_search_is_found_unbiased(offset_ms):
    """Within DEPTH_FIT_HALF_S of the search's end the parabola about the minimum had support on one
    side only (88 ms read 90.9-91.5) and from 95 ms no minimum lay inside (the offset stayed 0); the
    depth's grid now reaches past the end there, the estimate still within the search."""
    from pipelines.poses import prior_poses
    from pipelines.time_offset import estimate_time_offset
    from scanmap.config import load_config

    view, clouds = _depth_session(offset_ms / 1000, seed=5)
    cfg = load_config(None, {})
    out = estimate_time_offset(view, prior_poses(view, cfg.poses), clouds, cfg)
    print(offset_ms, out.to_dict())
    assert out.method == "depth" and out.status == "estimated, applied"
    assert abs(out.offset_s - offset_ms / 1000) < 0.002


def test_a_minimum_beyond_the_search_is_not_taken():
    """The grid reaches past the search's end only to bracket a minimum inside it: 130 ms is not found."""
    from pipelines.poses import prior_poses
    from pipelines.time_offset import estimate_time_offset
    from scanmap.config import load_config

    view, clouds = _depth_session(0.13, seed=5)
    cfg = load_config(None, {})
    out = estimate_time_offset(view, prior_poses(view, cfg.poses), clouds, cfg)
    print(out.to_dict())
    assert abs(out.offset_s) <= cfg.poses.time_offset_search_s


@pytest.mark.parametrize("seed", [3, 11])
def test_a_still_camera_reveals_no_offset_to_the_depth(seed):
    """Only the stream's jitter changes with the offset: the depth's estimate is not taken."""
    from pipelines.poses import prior_poses
    from pipelines.time_offset import depth_curve, fit_depth_offset
    from scanmap.config import load_config

    view, clouds = _depth_session(0.03, moving=False, seed=seed)
    cfg = load_config(None, {})
    fit = fit_depth_offset(depth_curve(view, prior_poses(view, cfg.poses), clouds, cfg.poses, 0.1))
    print("STILL", seed, fit.offset_s, fit.sigma_s, fit.halves_s)
    assert not fit.sigma_s <= cfg.poses.time_offset_depth_max_sigma_s


def test_a_jagged_floor_of_the_depth_cost_does_not_move_its_minimum():
    """Seed 985 (clutter, 25 ms latency): the summed depth cost was a floor from -64 to 0 ms, 5-10 %
    jagged between neighbouring 4 ms offsets and alike in every block of pairs; its lowest point and a
    parabola through +-3 grid steps gave -44 ms (halves -28 and -14, jackknife sigma 8 ms). A parabola
    over +-40 ms places the minimum from the cost's rise (20 draws: RMS 2.5 ms; +-3 steps: 6.1 ms)."""
    from pipelines.time_offset import DepthCurve, fit_depth_offset

    offsets = np.arange(-0.1, 0.1 + 1e-9, 0.004)
    true, k = -0.025, 200
    err = []
    for seed in range(20):
        rng = np.random.default_rng(seed)
        rise = 1.0 + 60.0 * (offsets - true) ** 2                       # +10 % at 40 ms
        jag = 1.0 + 0.06 * rng.uniform(-1, 1, len(offsets))             # the same in every pair
        cost = rise[:, None] * jag[:, None] * (1.0 + 0.02 * rng.normal(size=(len(offsets), k)))
        err.append(fit_depth_offset(DepthCurve(offsets, cost, np.linspace(0, 16, k))).offset_s - true)
    assert np.sqrt(np.mean(np.square(err))) < 0.0035, err


def _two_halves_curve(seed, steep_second, shift_second=0.0, true=-0.025, k=200):
    """A summed-cost-like DepthCurve of k pairs over 16 s in 10 blocks: the first half's cost rises by 10 %
    at 40 ms from `true`, the second half's by steep_second * 0.04 ** 2 from true + shift_second; each
    block has its own 3 % jag (its frames' tracker jitter) and each pair 1 % noise."""
    from pipelines.time_offset import DepthCurve

    rng = np.random.default_rng(seed)
    offsets = np.arange(-0.1, 0.1 + 1e-9, 0.004)
    cost = np.empty((len(offsets), k))
    for b in range(10):
        steep, centre = (60.0, true) if b < 5 else (steep_second, true + shift_second)
        jag = 1.0 + 0.03 * rng.uniform(-1, 1, len(offsets))
        block = (1.0 + steep * (offsets - centre) ** 2) * jag
        cost[:, b * k // 10:(b + 1) * k // 10] = block[:, None] * (1 + 0.01 * rng.normal(size=(len(offsets), k // 10)))
    return DepthCurve(offsets, cost, np.linspace(0, 16, k))


def test_a_half_whose_cost_barely_rises_does_not_veto_the_offset():
    """Seed 985 (clutter, 25 ms): the depth's estimate was 1.4 ms off, but its second half, whose cost rose
    9 % over 50 ms (the first half's 33 %), sat 50 ms away; the halves test (6 sigma of the whole) refused
    it, the rotations could not tell and the offset stayed 0 (25 ms off). A half's distance from the other
    is measured against that half's own sigma: 10 draws of a sharp first half and a nearly flat second
    (+0.6 % at 40 ms): main applied 1 of them."""
    from pipelines.time_offset import TimeOffset, _decide, fit_depth_offset
    from scanmap.config import load_config

    pc = load_config(None, {}).poses
    applied = 0
    for seed in range(10):
        fit = fit_depth_offset(_two_halves_curve(seed, 4.0))
        out = _decide(TimeOffset(method="depth"), fit, pc)
        print(seed, 1000 * (fit.offset_s + 0.025), fit.halves_s, fit.halves_sigma_s, out.status)
        if out.status == "estimated, applied":
            applied += 1
            assert abs(out.offset_s + 0.025) < 0.003
    assert applied >= 7


def test_two_sharp_halves_that_disagree_still_leave_the_offset_at_0():
    """Both halves well determined, 20 ms apart (a fault nobody found pulling one of them): refused."""
    from pipelines.time_offset import TimeOffset, _decide, fit_depth_offset
    from scanmap.config import load_config

    pc = load_config(None, {}).poses
    for seed in range(5):
        fit = fit_depth_offset(_two_halves_curve(seed, 60.0, shift_second=0.02))
        out = _decide(TimeOffset(method="depth"), fit, pc)
        print(seed, fit.offset_s, fit.halves_s, fit.halves_sigma_s, out.status)
        assert out.status == "halves disagree" and out.offset_s == 0.0


def test_an_uncertain_depth_estimate_is_the_fallback_where_the_rotations_cannot_tell(monkeypatch):
    """Seed 1161 (clutter, 57 ms): the depth gave 60 +- 15 ms with halves at 62 and 64 ms, beyond
    time_offset_depth_max_sigma_s (10 ms); the rotations were not observable and the offset stayed 0,
    57 ms off. Where the rotations cannot tell (here: no clouds to register), an estimate within
    time_offset_max_sigma_s whose halves agree is applied, with a warning note. (The depth cap is lowered
    under the synthetic curve's sigma instead of building a 15 ms curve.)"""
    from types import SimpleNamespace

    import pipelines.time_offset as to
    from scanmap.config import load_config

    curve = _two_halves_curve(0, 60.0, true=0.057)
    monkeypatch.setattr(to, "depth_curve", lambda *a, **k: curve)
    cfg = load_config(None, {"poses": {"time_offset_depth_max_sigma_s": 0.0005}})
    n = 40
    priors = SimpleNamespace(t=np.arange(n) * 0.2, healthy=np.ones(n, bool), segment=np.zeros(n, int),
                             T_world_camera=np.tile(np.eye(4), (n, 1, 1)), events=[])
    out = to.estimate_time_offset(SimpleNamespace(), priors, [None] * n, cfg)
    print(out.to_dict())
    assert out.method == "depth" and out.status == "estimated, applied"
    assert abs(out.offset_s - 0.057) < 0.003 and out.notes and "uncertain" in out.notes[0]


def test_correspondences_kept_across_a_block_of_offsets_give_the_exact_cost(monkeypatch):
    """_pair_cost finds correspondences every DEPTH_REQUERY-th offset and blends the neighbouring anchors'
    tangent planes between them (a fifth of the k-d tree queries): over +-100 ms the cost stays within 3 %
    of its range from the cost with correspondences found at every offset, and the parabola's vertex
    (what fit_depth_offset takes) within 0.5 ms."""
    from scipy.spatial import cKDTree

    import pipelines.time_offset as to

    rng = np.random.default_rng(5)
    pts, nrm = _scene(rng, 20000)
    src = pts[rng.choice(len(pts), 600, replace=False)]
    offsets = np.arange(-0.1, 0.1 + 1e-9, 0.004)
    # the source frame as seen at each offset: 0.4 m/s and 30 deg/s relative motion, truth at -24 ms
    T_ji = geometry.make_T(Rotation.from_rotvec(np.outer(offsets + 0.024, [0.1, 0.2, 0.5])).as_matrix(),
                           np.outer(offsets + 0.024, [0.3, -0.2, 0.1]))
    noisy = pts + rng.normal(0, 0.002, (len(pts), 1)) * nrm
    cloud_j = type("C", (), {"points": noisy, "normals": nrm})()
    tree = cKDTree(noisy)
    fast = to._pair_cost(tree, cloud_j, src, T_ji)
    monkeypatch.setattr(to, "DEPTH_REQUERY", 1)
    exact = to._pair_cost(tree, cloud_j, src, T_ji)
    assert np.all(np.isfinite(fast)) and np.all(np.isfinite(exact))
    assert np.max(np.abs(fast - exact)) < 0.03 * np.ptp(exact), np.max(np.abs(fast - exact)) / np.ptp(exact)
    v_fast, v_exact = (to._vertex(offsets, c, int(np.argmin(c))) for c in (fast, exact))
    assert abs(v_fast - v_exact) < 0.0005 and abs(v_exact + 0.024) < 0.002, (v_fast, v_exact)


def test_depth_pairs_stay_within_a_budget_linear_in_the_frames():
    """The depth's pairs grow with the frames, not faster (seed 7: 292 healthy pairs of 80 frames, 884 of
    160), and the budget keeps every gap and every stretch of the session."""
    from types import SimpleNamespace

    from pipelines.time_offset import DEPTH_MAX_GAP, DEPTH_PAIRS_PER_FRAME, _depth_pairs

    cloud = SimpleNamespace(points=np.zeros((60, 3)))
    for n in (80, 160):
        priors = SimpleNamespace(healthy=np.ones(n, bool), segment=np.zeros(n, int))
        pairs = _depth_pairs(priors, [cloud] * n)
        assert len(pairs) == DEPTH_PAIRS_PER_FRAME * n and len(set(pairs)) == len(pairs)
        gaps = np.array([j - i for i, j in pairs])
        assert set(gaps) == set(range(1, DEPTH_MAX_GAP + 1))
        for g in (1, DEPTH_MAX_GAP):     # each gap spread over the whole session
            first = np.array([i for i, j in pairs if j - i == g])
            assert first.min() < n // 8 and first.max() > n - n // 8 - g


def test_the_depth_reads_a_slow_streams_rotation_averaged_over_its_neighbouring_samples():
    """At 30 Hz the depth reads the rotation averaged over +-2 sample intervals (symmetric: a smooth turn
    is read where it is, no shift in time: only its amplitude, by its curvature over the window), so white
    rotation jitter reaches it with about half its size (the recorded 30 Hz seed 5930 was 6.0 ms off from
    it); a 1000 Hz stream's window stays +-8 ms."""
    from pipelines.time_offset import DEPTH_SMOOTH_SAMPLES, SMOOTH_HALF_S, _sample_half_window, _smoothed_poses

    smooth = _stream(30.0, seed=5)
    rng = np.random.default_rng(6)
    T = smooth.T_tracking_tracker.copy()
    T[:, :3, :3] = T[:, :3, :3] @ Rotation.from_rotvec(rng.normal(0, np.radians(0.03), (len(T), 3))).as_matrix()
    noisy = PoseStream(smooth.t, T, smooth.valid)
    half = _sample_half_window(noisy, DEPTH_SMOOTH_SAMPLES)
    assert half == pytest.approx(DEPTH_SMOOTH_SAMPLES / 30.0)
    assert _sample_half_window(_stream(1000.0), DEPTH_SMOOTH_SAMPLES) == SMOOTH_HALF_S
    t = np.linspace(2, 18, 400)
    truth = smooth.at(t)[0]

    def err_deg(T_read):
        return np.degrees(np.linalg.norm(Rotation.from_matrix(np.swapaxes(truth[:, :3, :3], 1, 2) @ T_read[:, :3, :3]).as_rotvec(), axis=1))

    read_smooth, ok = _smoothed_poses(smooth, t, half)
    assert ok.all() and np.abs(read_smooth[:, :3, 3] - truth[:, :3, 3]).max() < 1e-12
    # a turn of up to 70 deg/s^2 is read within its curvature over +-67 ms, and where it is in time
    assert err_deg(read_smooth).max() < 0.1
    lags = np.arange(-10, 11) * 0.001
    lag_err = [np.mean(np.degrees(np.linalg.norm(Rotation.from_matrix(np.swapaxes(smooth.at(t + d)[0][:, :3, :3], 1, 2)
                                                                       @ read_smooth[:, :3, :3]).as_rotvec(), axis=1)))
               for d in lags]
    assert abs(lags[int(np.argmin(lag_err))]) <= 0.001

    def jitter_deg(T_read, T_clean):    # what the jitter adds to a read
        return np.degrees(np.linalg.norm(Rotation.from_matrix(np.swapaxes(T_clean[:, :3, :3], 1, 2) @ T_read[:, :3, :3]).as_rotvec(), axis=1))

    raw, smoothed = jitter_deg(noisy.at(t)[0], truth), jitter_deg(_smoothed_poses(noisy, t, half)[0], read_smooth)
    print("rotation jitter in the read, deg, raw / smoothed:", raw.mean(), smoothed.mean())
    assert smoothed.mean() < 0.6 * raw.mean()


def test_offset_recovered_from_the_depth_of_a_slow_stream_whose_rotation_jitters():
    """30 Hz, 0.03 deg rotation jitter a sample (seed 5930's drawn level): the depth still finds the offset."""
    from pipelines.poses import prior_poses
    from pipelines.time_offset import estimate_time_offset
    from scanmap.config import load_config

    view, clouds = _depth_session(-0.045, seed=4, rate=30.0, rot_jitter_deg=0.03)
    cfg = load_config(None, {})
    out = estimate_time_offset(view, prior_poses(view, cfg.poses), clouds, cfg)
    print(out.to_dict())
    assert out.method == "depth" and out.status == "estimated, applied"
    assert abs(out.offset_s + 0.045) < 0.003
