"""Tracker priors: the faults real Lighthouse trackers produce are found and flagged."""
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipelines.poses import prior_poses
from scanmap.config import PosesConfig
from scanmap.geometry import make_T, pose_error
from scanmap.session import FrameRecord, PoseStream


def _path(t):
    p = np.stack([0.4 * np.cos(0.3 * t), 0.4 * np.sin(0.3 * t), 1.0 + 0.05 * np.sin(t)], axis=1)
    R = Rotation.from_euler("zyx", np.stack([0.3 * t, 0.1 * np.sin(t), 0.05 * t], axis=1)).as_matrix()
    return make_T(R, p)


def _session(T_stream, valid, t, frame_t, T_tracker_camera=np.eye(4)):
    frames = [FrameRecord(i, float(ti), f"depth/{i:06d}.png", "", None) for i, ti in enumerate(frame_t)]
    return SimpleNamespace(poses=PoseStream(t, T_stream, valid), frames=frames, T_tracker_camera=T_tracker_camera)


def _stream(seed=0, jitter=0.0005):
    rng = np.random.default_rng(seed)
    t = np.arange(0, 20, 1 / 250)
    T_true = _path(t)
    T = T_true.copy()
    T[:, :3, 3] += rng.normal(0, jitter, (len(t), 3))
    return t, T_true, T


def test_healthy_stream_has_no_flags():
    t, T_true, T = _stream()
    ft = np.arange(0.2, 19.8, 0.2)
    pri = prior_poses(_session(T, np.ones(len(t), bool), t, ft), PosesConfig())
    assert not any(f.any() for f in pri.flags.values()), pri.events
    assert (pri.segment == 0).all()
    d, _ = pose_error(pri.T_world_camera, _path(ft))
    assert d.max() < 0.002


def test_jump_frozen_loss_are_flagged_and_jump_is_removed():
    t, T_true, T = _stream(1)
    valid = np.ones(len(t), bool)
    jump = (t >= 5.0) & (t < 6.0)
    T[jump, :3, 3] += [0.02, -0.01, 0.005]
    T[jump, :3, :3] = Rotation.from_euler("x", 0.25, degrees=True).as_matrix() @ T[jump, :3, :3]
    frozen = (t >= 9.0) & (t < 9.8)
    T[frozen] = T[np.flatnonzero(frozen)[0]]
    lost = (t >= 13.0) & (t < 13.5)
    valid[lost] = False
    bias = make_T(Rotation.from_euler("z", 0.3, degrees=True).as_matrix(), [0.015, 0, 0])
    T[t >= 13.5] = bias @ T[t >= 13.5]
    T[lost] = np.nan  # what a lost tracker reports
    ft = np.arange(0.2, 19.8, 0.2)
    pri = prior_poses(_session(T, valid, t, ft), PosesConfig())
    kinds = sorted(e.kind for e in pri.events)
    assert kinds == ["frozen", "jump", "loss"], pri.events
    inj = (ft > 5.0) & (ft < 6.0)
    assert pri.flags["jump"][inj].all() and not pri.flags["jump"][ft < 4.9].any()
    assert pri.flags["frozen"][(ft > 9.05) & (ft < 9.75)].all()
    assert pri.flags["invalid"][(ft > 13.05) & (ft < 13.45)].all()
    assert (pri.segment[ft > 13.6] == 1).all() and (pri.segment[ft < 12.9] == 0).all()
    # the jump offset is removed from the prior (to about a millimetre)
    d, a = pose_error(pri.T_world_camera[inj], _path(ft[inj]))
    assert d.max() < 0.002 and np.degrees(a).max() < 0.05, (d, np.degrees(a))


def test_unreturned_step_starts_a_new_segment():
    t, T_true, T = _stream(2)
    T[t >= 8.0, :3, 3] += [0.0, 0.02, 0.0]
    ft = np.arange(0.2, 19.8, 0.2)
    pri = prior_poses(_session(T, np.ones(len(t), bool), t, ft), PosesConfig())
    assert [e.kind for e in pri.events] == ["step"]
    assert (pri.segment[ft > 8.1] == 1).all() and (pri.segment[ft < 7.9] == 0).all()


@pytest.mark.parametrize("rate, n_out", [(250, 1), (250, 3), (30, 6)])
def test_an_excursion_shorter_than_the_step_window_is_no_new_segment(rate, n_out):
    """A sample marked valid that is wrong (19 mm, simulate --seed 622) or a jump of a 30 Hz stream
    shorter than the 12-sample fit window steps out and back inside one window: it was kept as one
    unreturned step and started a segment (seed 622: a segment 0 of one frame, the map frame then a
    stepped segment 34 mm off)."""
    rng = np.random.default_rng(rate + n_out)
    t = np.arange(0, 20, 1 / rate)
    T = _path(t)
    T[:, :3, 3] += rng.normal(0, 0.0005, (len(t), 3))
    i0 = int(np.searchsorted(t, 1.15))
    T[i0:i0 + n_out, :3, 3] += [0.019, 0.0, 0.0]
    ft = np.arange(0.9, 19.8, 0.2)
    pri = prior_poses(_session(T, np.ones(len(t), bool), t, ft), PosesConfig())
    assert not [e for e in pri.events if e.kind == "step"], pri.events
    assert (pri.segment == 0).all()


def test_nan_and_sparse_streams_do_not_crash():
    t = np.array([0.0, 0.1, 0.2])
    T = np.repeat(np.eye(4)[None], 3, axis=0)
    T[1] = np.nan
    pri = prior_poses(_session(T, np.array([True, False, True]), t, np.array([0.0, 0.1, 0.5])), PosesConfig())
    assert pri.flags["invalid"][2]
    assert np.all(np.isfinite(pri.T_world_camera))
