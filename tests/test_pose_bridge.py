"""The bridged init of a frame: interpolated between trusted frames, the tracker's relative motion
carried beyond them (not the last trusted pose held)."""
import numpy as np
from scipy.spatial.transform import Rotation

from pipelines.pose_bridge import bridge_pose
from scanmap import geometry


def _path(t):
    """A camera turning and moving on an arc: poses (len(t), 4, 4)."""
    return np.array([geometry.make_T(Rotation.from_euler("z", 0.5 * x).as_matrix(),
                                     [np.cos(x), np.sin(x), 0.2 * x]) for x in t])


def test_beyond_the_trusted_frames_the_tracker_motion_is_carried_with_their_correction():
    seed = int(np.random.default_rng().integers(0, 2 ** 31))
    print("seed", seed)
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 3, 16)
    T_true = _path(t)
    # one rigid bias of the tracking frame over every prior; the trusted frames 0-5 are corrected
    B = geometry.make_T(Rotation.from_rotvec(rng.uniform(-0.02, 0.02, 3)).as_matrix(), rng.uniform(-0.03, 0.03, 3))
    P = B @ T_true
    a = np.arange(6)
    for i in (9, 15):
        T = bridge_pose(t[a], T_true[a], P[a], t[i], P[i])
        d, ang = geometry.pose_error(T, T_true[i])
        assert d < 1e-9 and ang < 1e-9, (i, d, ang)
    # the pose held from the last trusted frame would be the camera's motion off
    d_hold, _ = geometry.pose_error(T_true[5], T_true[15])
    assert d_hold > 0.5


def test_between_trusted_frames_and_without_a_prior_the_poses_are_interpolated():
    t = np.linspace(0, 3, 16)
    T_true = _path(t)
    a = np.array([0, 1, 2, 10, 11])
    expect = geometry.interpolate_poses(t[a], T_true[a], t[6:7])[0]
    wrong = geometry.make_T(np.eye(3), [5.0, 5.0, 5.0])     # a prior the stream doubts plays no part
    assert np.allclose(bridge_pose(t[a], T_true[a], T_true[a], t[6], wrong), expect)
    assert np.allclose(bridge_pose(t[a], T_true[a], T_true[a], t[14], None), T_true[11])
