"""A segment's bias corrected in the directions its votes' information constrains (pipelines.segment_partial):
the tracker kept along a weak direction unless the votes move it there, nothing decided along a free one."""
import numpy as np
import pytest

from pipelines.segment_partial import constrained_correction

LENGTH = 2.0


def _information(rng, weights, n=3000):
    """Point-to-plane information (6, 6) about the origin of n points on planes whose normals are drawn
    from the world axes with probabilities `weights` (x, y, z) over a 2 m cube, 2 m ahead."""
    axes = rng.choice(3, size=n, p=np.asarray(weights) / np.sum(weights))
    normal = np.eye(3)[axes]
    p = rng.uniform(-1, 1, (n, 3)) + [0, 0, LENGTH]
    J = np.concatenate([np.cross(p, normal), normal], axis=1)
    return J.T @ J, n


def _votes(rng, bias, weights, k=6, slide_m=0.0):
    """k votes of the twist `bias` (6,), each from its own information, with 0.3 mm of noise and a slide
    of up to slide_m along x (where weights make the geometry weak)."""
    H, x, count = [], [], []
    for _ in range(k):
        h, n = _information(rng, weights)
        noise = np.r_[rng.normal(0, 0.0003 / LENGTH, 3), rng.normal(0, 0.0003, 3)]
        noise[3] += rng.uniform(-slide_m, slide_m)
        H.append(h), x.append(np.asarray(bias, float) + noise), count.append(n)
    return H, x, count


def _fuse(H, x, count):
    return constrained_correction(H, x, count, LENGTH, strong=0.002, free=0.0005, agree_m=0.005,
                                  weak_move_m=0.0015, min_votes=2)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_constrained_part_of_the_bias_is_corrected_and_the_weak_part_kept(seed):
    # x is held by few points (weak, above the free floor): a bias in y, z and the turns is corrected,
    # x keeps the tracker (the votes ask nothing there)
    rng = np.random.default_rng(seed)
    bias = np.r_[0.002 / LENGTH, -0.003 / LENGTH, 0.001 / LENGTH, 0.0, 0.012, -0.006]
    out = _fuse(*_votes(rng, bias, (0.002, 1, 1)))
    assert out["x"] is not None, out
    assert 0 < out["strong"] < 6 and out["constraint"] < 0.002, out
    err = out["x"] - bias
    assert abs(err[4]) < 0.0005 and abs(err[5]) < 0.0005 and abs(out["x"][3]) < 0.0015, (out["x"], bias)


def test_a_bias_along_the_weak_direction_is_refused():
    # the votes agree on 6 mm along x, which the geometry holds only weakly: the tracker's x is the faulted
    # one, so it cannot be kept, and ICP's x is not constrained enough to apply
    rng = np.random.default_rng(3)
    bias = np.r_[0.0, 0.0, 0.0, 0.006, 0.004, 0.0]
    out = _fuse(*_votes(rng, bias, (0.002, 1, 1)))
    assert out["x"] is None and "weakly constrained" in out["why"], out
    assert out["weak_move_mm"] > 3, out


def test_a_free_direction_decides_nothing():
    rng = np.random.default_rng(4)
    bias = np.r_[0.0, 0.0, 0.0, 0.0, 0.01, 0.0]
    out = _fuse(*_votes(rng, bias, (0.0, 1, 1)))
    assert out["x"] is None and "free" in out["why"], out


def test_votes_that_disagree_in_the_constrained_directions_are_not_fused():
    rng = np.random.default_rng(5)
    H, x, count = _votes(rng, np.r_[0, 0, 0, 0, 0.01, 0.0], (0.002, 1, 1), k=3)
    x[1] = x[1] + np.r_[0, 0, 0, 0, 0.02, 0]
    x[2] = x[2] + np.r_[0, 0, 0, 0, -0.02, 0]
    out = _fuse(H, x, count)
    assert out["x"] is None and "agree" in out["why"], out
