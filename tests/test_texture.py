"""pipelines.texture: the robust rigid fit of 3-D keypoint matches and the pooled segment vote."""
import numpy as np
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from pipelines.stitching.features import Features
from pipelines.texture import Keypoints, decisive, kabsch, ransac_rigid, segment_vote, weighted_rigid
from scanmap import geometry
from scanmap.config import load_config


# a fit's error is judged by its own covariance: the squared Mahalanobis distance of the twist to the truth
# is chi-square with 6 degrees of freedom where the noise model holds, and below it where the model is
# conservative (the fixed 1.5 mm / 0.05 deg bounds of session 12 failed 23/150 and 4/60 draws at 2.3 sigma)
BOUND = chi2.ppf(1 - 1e-6, 6)


def _mahalanobis(fit, C_true):
    """x^T cov^-1 x of the twist x about fit.pivot that takes fit.C to C_true (segment_partial.from_twist's convention)."""
    E = C_true @ np.linalg.inv(fit.C)
    R, p = E[:3, :3], fit.pivot
    x = np.r_[Rotation.from_matrix(R).as_rotvec(), E[:3, 3] - p + R @ p]
    return float(x @ np.linalg.solve(fit.cov, x))


def _bias(rng, mm=14.0, deg=0.5):
    axis = rng.normal(size=3)
    R = geometry.exp_se3(np.r_[np.zeros(3), np.radians(deg) * axis / np.linalg.norm(axis)])[:3, :3]
    t = rng.normal(size=3)
    return geometry.make_T(R, mm / 1000 * t / np.linalg.norm(t))


def _desk(rng, n):
    """n points of a desk scene 1-2 m away: most on one plane (what leaves ICP two directions free)."""
    p = np.c_[rng.uniform(-0.8, 0.8, n), rng.uniform(-0.5, 0.5, n), np.full(n, 1.5)]
    p[: n // 5, 2] -= rng.uniform(0.1, 0.4, n // 5)
    return p


def test_kabsch_recovers_a_transform_and_ransac_ignores_wrong_matches():
    seed = int(np.random.SeedSequence().entropy % 100_000)
    print("seed", seed)
    rng = np.random.default_rng(seed)
    C = _bias(rng)
    P = _desk(rng, 300)
    Q = P @ C[:3, :3].T + C[:3, 3] + rng.normal(scale=0.002, size=P.shape)
    wrong = rng.random(len(P)) < 0.4
    Q[wrong] = rng.permutation(Q[wrong])
    inl = ransac_rigid(P, Q, np.full(len(P), 0.01))
    assert np.mean(inl[~wrong]) > 0.95 and np.mean(inl[wrong]) < 0.05
    cov = np.tile(np.eye(3) * 0.002 ** 2, (int(inl.sum()), 1, 1))
    fit = weighted_rigid(P[inl], Q[inl], cov, cov, P.mean(axis=0))
    assert _mahalanobis(fit, C) < BOUND, geometry.pose_error(fit.C, C)
    # Kabsch of the true matches (equal weights: the same estimate up to the few matches RANSAC judged otherwise)
    assert _mahalanobis(fit, kabsch(P[~wrong][None], Q[~wrong][None])[0]) < BOUND
    assert fit.rms_after < fit.rms_before
    assert np.all(np.linalg.eigvalsh(fit.cov) > 0)


def _keypoints(pts_world, T_world_camera, desc):
    p = (pts_world - T_world_camera[:3, 3]) @ T_world_camera[:3, :3]
    return Keypoints(Features(np.zeros((len(p), 2), np.float32), desc, np.ones(len(p), np.float32)), p, 500.0)


def test_segment_vote_finds_a_switching_bias_on_a_plane_and_its_halves_agree():
    seed = int(np.random.SeedSequence().entropy % 100_000)
    print("seed", seed)
    rng = np.random.default_rng(seed)
    cfg = load_config(None, {}).registration
    world = _desk(rng, 600)
    desc = rng.integers(0, 256, size=(len(world), 128)).astype(np.uint8)
    T = np.array([geometry.make_T(np.eye(3), [0.05 * k, 0.0, 0.0]) for k in range(8)])
    C = _bias(rng)
    kps = []
    for k in range(8):
        sel = rng.random(len(world)) < 0.6
        noisy = world[sel] + rng.normal(scale=0.002, size=(sel.sum(), 3))
        kps.append(_keypoints(noisy, T[k], desc[sel]))
    T_prior = T.copy()
    T_prior[4:] = geometry.invert(C) @ T[4:]        # the segment's tracker poses carry the bias
    pairs = [(j, i) for j in range(4, 8) for i in range(4)]
    v = segment_vote(kps, T_prior, pairs, T_prior[4:, :3, 3].mean(axis=0), 1.5, cfg)
    assert v.fit is not None and decisive(v, cfg, 2)
    assert _mahalanobis(v.fit, C) < BOUND, geometry.pose_error(v.fit.C, C)
    # without the bias the vote says the tracker is right, within its own uncertainty
    v0 = segment_vote(kps, T, pairs, T[4:, :3, 3].mean(axis=0), 1.5, cfg)
    assert _mahalanobis(v0.fit, np.eye(4)) < BOUND, geometry.pose_error(v0.fit.C, np.eye(4))


def test_segment_vote_without_matches_says_nothing():
    cfg = load_config(None, {}).registration
    empty = Keypoints(Features(np.zeros((0, 2), np.float32), np.zeros((0, 128), np.uint8), np.zeros(0, np.float32)),
                      np.zeros((0, 3)), 500.0)
    v = segment_vote([empty, empty], np.tile(np.eye(4), (2, 1, 1)), [(1, 0)], np.zeros(3), 1.0, cfg)
    assert v.fit is None and not decisive(v, cfg, 2) and v.reason
