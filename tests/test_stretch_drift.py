"""pipelines.stretch_drift: stretches of trusted frames, the checks' weights and the drift model's fit."""
import numpy as np
from scipy.stats import chi2

from pipelines.stretch_drift import _design, check_weight, fit_drift, move_sizes, moves, spread, stretches


def test_stretches_break_at_trusted_frames_outside_them_and_at_segments():
    eligible = np.array([0, 1, 1, 1, 0, 1, 1, 1, 1, 1, 1, 1], bool)
    trusted = np.array([1, 1, 1, 1, 1, 1, 0, 1, 1, 1, 1, 1], bool)     # frame 6 untrusted: no break
    segment = np.array([0, 0, 0, 0, 0, 0, 0, 0, 0, 1, 1, 1])
    runs = stretches(eligible, trusted, segment, 3)
    assert [r.tolist() for r in runs] == [[1, 2, 3], [5, 7, 8], [9, 10, 11]]
    assert [r.tolist() for r in stretches(eligible, trusted, segment, 4)] == []


def test_spread_leaves_the_first_frame_out_and_keeps_the_last():
    members = np.arange(10, 40)
    far = spread(members, 5)
    assert len(far) == 5 and far[-1] == 39 and 10 not in far
    assert spread(members[:4], 5).tolist() == [11, 12, 13]


def _info(rng, free_axis=None):
    J = rng.normal(size=(400, 6))
    if free_axis is not None:
        J[:, free_axis] = 0.0
    return J.T @ J


def test_a_check_weight_adds_the_floor_and_leaves_a_free_direction_free():
    rng = np.random.default_rng(5)
    H, q, P = _info(rng), np.array([0.3, -0.2, 1.0]), np.zeros(3)
    W = check_weight(H, 1e-6, q, q, 2.0, 0.0005)
    F = np.diag([(0.0005 / 2.0) ** 2] * 3 + [0.0005 ** 2] * 3)
    assert np.allclose(W, np.linalg.inv(1e-6 * np.linalg.inv(H) + F), rtol=1e-6)
    W_free = check_weight(_info(rng, free_axis=3), 1e-6, q, P, 2.0, 0.0005)
    assert np.isfinite(W_free).all()
    # about q the free translation x has no information; about P it still has none along x alone
    W_q = check_weight(_info(rng, free_axis=3), 1e-6, q, q, 2.0, 0.0005)     # about q: x translation free
    assert W_q[3, 3] < 1e-6 * np.max(np.diag(W_q))


def _draws(rng, theta, n=8, s2=1e-6, sigma=0.0005, free_axis=None):
    """n checks along a stretch: their times, twists (the model plus each check's noise) and weights."""
    tau = np.sort(rng.uniform(0.1, 1.0, n))
    x, W = [], []
    for s in tau:
        H = _info(rng, free_axis)
        cov = s2 * np.linalg.pinv(H) + np.diag([(sigma / 2.0) ** 2] * 3 + [sigma ** 2] * 3)
        if free_axis is not None:
            cov[free_axis, free_axis] = 0.0
        x.append(moves(theta, [s])[0] + rng.multivariate_normal(np.zeros(6), cov))
        W.append(check_weight(H, s2, np.zeros(3), np.zeros(3), 2.0, sigma))
    return tau, np.array(x), np.array(W)


def test_no_drift_is_not_significant_on_any_draw():
    seed = int(np.random.SeedSequence().entropy % 2 ** 31)
    print("seed", seed)
    rng = np.random.default_rng(seed)
    hits = 0
    for _ in range(40):
        tau, x, W = _draws(rng, np.zeros(9))
        hits += fit_drift(x, W, tau, 2.0, 0.005, 0.001)["significant"]
    assert hits <= 2       # alpha 0.001 over 40 fits: more than two would be a wrong test statistic


def test_a_turn_about_the_start_and_a_linear_drift_are_found():
    seed = int(np.random.SeedSequence().entropy % 2 ** 31)
    print("seed", seed)
    rng = np.random.default_rng(seed)
    for _ in range(30):
        theta = np.zeros(9)
        theta[:3] = rng.normal(size=3) * np.deg2rad(0.15) / np.sqrt(3)     # a turn about the start
        theta[6:] = rng.normal(size=3) * 0.003 / np.sqrt(3)                # 3 mm over the stretch
        tau, x, W = _draws(rng, theta)
        fit = fit_drift(x, W, tau, 2.0, 0.005, 0.001)
        P, pos = np.zeros(3), rng.normal(size=(len(tau), 3))
        true = move_sizes(moves(theta, tau), P, pos)
        if true.max() > 0.003:
            assert fit["significant"]
        # within the fit's own uncertainty: the checks' information about theta (the prior's pull is
        # ~1 % of it); 30,000 draws: median 8.1 (chi2_9's 8.3), max 41.9. A bound in mm (half the drift
        # or 1 mm) failed 28 of 9,000 draws: a turn's error grows with the distance from the start
        N = sum(_design(s).T @ w @ _design(s) for s, w in zip(tau, W))
        e = fit["theta"] - theta
        assert e @ N @ e < chi2.ppf(1 - 1e-6, 9)


def test_a_direction_the_geometry_leaves_free_keeps_the_tracker_pose():
    rng = np.random.default_rng(11)
    theta = np.zeros(9)
    theta[6] = 0.004            # drifts 4 mm in x, which no check constrains
    tau, x, W = _draws(rng, theta, free_axis=3)
    x[:, 3] += 0.02             # ... and whatever ICP says there is noise
    fit = fit_drift(x, W, tau, 2.0, 0.005, 0.001)
    assert abs(fit["theta"][6]) < 1e-4
