"""Segment 0 is the map frame: a map built in a later segment's frame is moved back by the repair of
segment 0's healthy frames."""
import numpy as np
from scipy.spatial.transform import Rotation

from pipelines.map_anchor import first_segment_anchor
from scanmap import geometry


def _poses(rng, m):
    return np.array([geometry.make_T(Rotation.from_rotvec(rng.normal(0, 0.5, 3)).as_matrix(), rng.uniform(-2, 2, 3))
                     for _ in range(m)])


def test_the_repair_of_segment_0s_frame_moves_the_map_into_its_frame():
    seed = int(np.random.default_rng().integers(0, 2 ** 31))
    print("seed", seed)
    rng = np.random.default_rng(seed)
    T_true = _poses(rng, 8)
    B = geometry.make_T(Rotation.from_rotvec(rng.uniform(-0.02, 0.02, 3)).as_matrix(), rng.uniform(-0.03, 0.03, 3))
    segment = np.array([0] + [1] * 7)
    T_final = B @ T_true               # the map in segment 1's frame, frame 0 repaired onto it
    status = ["repaired"] + ["tracker"] * 7
    healthy = np.ones(8, bool)
    A = first_segment_anchor(T_final, T_true, status, segment, healthy, ref=1)
    assert np.allclose(A @ T_final, T_true, atol=1e-9)
    assert first_segment_anchor(T_final, T_true, status, segment, healthy, ref=0) is None
    for other in ("verified", "rejected", "tracker"):
        assert first_segment_anchor(T_final, T_true, [other] + status[1:], segment, healthy, ref=1) is None
    assert first_segment_anchor(T_final, T_true, status, segment, np.r_[False, healthy[1:]], ref=1) is None
    # two healthy frames in segment 0 that were not the map frame disagreed: no anchor from either
    assert first_segment_anchor(T_final, T_true, status[:1] * 2 + status[2:], np.r_[0, 0, segment[2:]], healthy,
                                ref=1) is None


def test_a_weakly_held_frame_moves_the_map_along_the_directions_it_holds_and_not_along_a_free_one():
    from pipelines.map_anchor import weak_anchor
    from pipelines.segment_partial import twist

    seed = int(np.random.default_rng().integers(0, 2 ** 31))
    print("seed", seed)
    rng = np.random.default_rng(seed)
    T_prior = _poses(rng, 1)[0]
    C = geometry.make_T(Rotation.from_rotvec(rng.uniform(-0.01, 0.01, 3)).as_matrix(), rng.uniform(-0.03, 0.03, 3))
    T_icp = C @ T_prior                 # the frame's ICP pose in the map: its tracker pose moved by the bias
    pivot, length, count = T_icp[:3, 3], 1.5, 5000
    S = np.diag([1 / length] * 3 + [1.0] * 3)
    V = np.linalg.qr(rng.normal(size=(6, 6)))[0]
    per = np.array([1e-5, 0.0009, 0.01, 0.05, 0.2, 0.6])      # a free direction, a weak one, four strong
    H = np.linalg.inv(S) @ V @ np.diag(per * count) @ V.T @ np.linalg.inv(S)
    A, info = weak_anchor(T_icp, T_prior, H, count, length, pivot, 0.0005)
    assert info["anchor_directions"] == 5
    y = V.T @ np.linalg.solve(S, twist(C, pivot))
    kept = V.T @ np.linalg.solve(S, twist(geometry.invert(A), pivot))
    assert np.allclose(kept[1:], y[1:], atol=1e-9) and abs(kept[0]) < 1e-9
    assert np.isclose(info["anchor_dropped_mm"], 1000 * abs(y[0]), rtol=1e-6)
    # every direction held: the map lands exactly in segment 0's frame
    A_all, _ = weak_anchor(T_icp, T_prior, H, count, length, pivot, 1e-6)
    assert np.allclose(A_all @ T_icp, T_prior, atol=1e-9)
    assert weak_anchor(T_icp, T_prior, H, count, length, pivot, 1.0)[0] is None
