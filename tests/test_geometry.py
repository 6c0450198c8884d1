import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from scanmap import geometry as g

finite = st.floats(-10, 10, allow_nan=False)


@st.composite
def poses(draw, n=None):
    k = n or 1
    seed = draw(st.integers(0, 2**31))
    rng = np.random.default_rng(seed)
    R = Rotation.random(k, random_state=seed).as_matrix()
    t = rng.uniform(-5, 5, (k, 3))
    T = g.make_T(R, t)
    return T if n else T[0]


@settings(max_examples=60, deadline=None)
@given(poses(), poses())
def test_inverse_of_compose(A, B):
    AB = g.compose(A, B)
    assert np.allclose(g.invert(AB), g.invert(B) @ g.invert(A), atol=1e-9)
    assert np.allclose(g.invert(A) @ A, np.eye(4), atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(poses(n=5))
def test_pose7_round_trip(T):
    t, q = g.pose7_from_T(T)
    assert np.all(q[:, 3] >= 0)
    assert np.allclose(np.linalg.norm(q, axis=1), 1)
    assert np.allclose(g.T_from_pose7(t, q), T, atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(poses(n=3))
def test_se3_exp_log_round_trip(T):
    xi = g.log_se3(T)
    assert np.allclose(g.exp_se3(xi), T, atol=1e-8)


def test_exp_small_angle_is_translation():
    T = g.exp_se3(np.array([0.1, -0.2, 0.3, 0, 0, 0]))
    assert np.allclose(T[:3, :3], np.eye(3))
    assert np.allclose(T[:3, 3], [0.1, -0.2, 0.3])


@settings(max_examples=40, deadline=None)
@given(poses(n=6))
def test_interpolation_hits_keys_and_midpoints(T):
    t = np.arange(6) * 0.5
    out = g.interpolate_poses(t, T, t)
    assert np.allclose(out, T, atol=1e-9)
    mid = g.interpolate_poses(t, T, t[:-1] + 0.25)
    assert np.allclose(mid[:, :3, 3], (T[:-1, :3, 3] + T[1:, :3, 3]) / 2)
    # the midpoint rotation is halfway along the geodesic between neighbours
    d_left = g.rotation_angle(np.swapaxes(T[:-1, :3, :3], 1, 2) @ mid[:, :3, :3])
    d_right = g.rotation_angle(np.swapaxes(mid[:, :3, :3], 1, 2) @ T[1:, :3, :3])
    assert np.allclose(d_left, d_right, atol=1e-7)


def test_interpolation_clamps_outside_range():
    T = g.make_T(np.eye(3)[None].repeat(2, 0), np.array([[0, 0, 0], [1, 0, 0.0]]))
    out = g.interpolate_poses(np.array([0.0, 1.0]), T, np.array([-1.0, 2.0]))
    assert np.allclose(out[0], T[0]) and np.allclose(out[1], T[1])


def test_transform_points_and_pose_error():
    T = g.make_T(Rotation.from_euler("z", 90, degrees=True).as_matrix(), [1, 2, 3])
    assert np.allclose(g.transform_points(T, np.array([[1.0, 0, 0]])), [[1, 3, 3]])
    d, a = g.pose_error(T, T @ g.make_T(Rotation.from_euler("x", 1, degrees=True).as_matrix(), [0.003, 0, 0.004]))
    assert np.isclose(d, 0.005) and np.isclose(np.degrees(a), 1.0)


def test_average_rotations_of_noisy_copies_is_close():
    rng = np.random.default_rng(1)
    R0 = Rotation.from_euler("xyz", [10, 20, 30], degrees=True)
    noise = Rotation.from_rotvec(rng.normal(0, np.radians(0.5), (200, 3)))
    mean = g.average_rotations((noise * R0).as_matrix())
    assert np.degrees(g.rotation_angle(mean.T @ R0.as_matrix())) < 0.2  # sample mean of this noise: 0.13 deg
    T = g.make_T((noise * R0).as_matrix(), rng.normal([1, 2, 3], 0.001, (200, 3)))
    assert np.allclose(g.average_poses(T)[:3, 3], [1, 2, 3], atol=3e-4)


def test_interpolation_tolerates_repeated_and_unsorted_times():
    T = g.make_T(np.eye(3)[None].repeat(4, 0), np.array([[0, 0, 0], [5, 0, 0], [1, 0, 0], [2, 0, 0.0]]))
    out = g.interpolate_poses(np.array([0.0, 1.0, 1.0, 2.0]), T, np.array([0.5, 1.5]))
    assert np.allclose(out[:, 0, 3], [0.5, 1.5])
    out = g.interpolate_poses(np.array([2.0, 0.0]), T[[3, 0]], np.array([1.0]))
    assert np.allclose(out[0, 0, 3], 1.0)


def test_rotation_angle_is_exact_near_identity_and_half_turn():
    R = Rotation.random(500, random_state=3)
    assert np.abs(g.rotation_angle(R.as_matrix()) - R.magnitude()).max() < 1e-12
    I = np.eye(3)
    I[0, 1] = 1e-16                    # a last-bit difference: arccos of the trace made it 2e-8 rad
    assert g.rotation_angle(I) < 1e-15
    assert abs(g.rotation_angle(Rotation.from_rotvec([0, np.pi, 0]).as_matrix()) - np.pi) < 1e-12
