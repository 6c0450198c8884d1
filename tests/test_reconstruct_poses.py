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


def _timed_stream(rate, seed, drop=0.0, stamp_jitter=0.0, jitter=0.0005, t_end=12.0):
    """_path sampled at `rate` with half white, half 20 ms-correlated jitter (the simulator's), time-stamp
    jitter and a share of dropped samples: (t stamped, T true, T measured, keep, t true)."""
    rng = np.random.default_rng([seed, int(rate)])
    t = np.arange(0, t_end, 1 / rate)
    T_true = _path(t)
    a = np.exp(-1 / (rate * 0.02))
    corr = np.zeros((len(t), 3))
    drive = rng.normal(0, np.sqrt(1 - a * a), (len(t), 3))
    for k in range(1, len(t)):
        corr[k] = a * corr[k - 1] + drive[k]
    T = T_true.copy()
    T[:, :3, 3] += jitter * np.sqrt(0.5) * (rng.normal(size=(len(t), 3)) + corr)
    ts = t + np.minimum(stamp_jitter, 0.2 / rate) * rng.normal(size=len(t))
    ts = np.maximum.accumulate(ts) + 1e-9 * np.arange(len(t))
    keep = rng.uniform(size=len(t)) >= drop
    return ts, T_true, T, keep, t


def _dead_reckon(t, T_true, T, t0, t1, drift_m):
    """An IMU-only stretch as the simulator makes it: the true pose without jitter, drifting
    quadratically to drift_m (over true times t), then back to the optical solution."""
    m = (t >= t0) & (t < t1)
    s = (t[m] - t0) / (t1 - t0)
    T[m] = T_true[m]
    T[m, :3, 3] += np.outer(s ** 2, [drift_m, 0.4 * drift_m, 0.0])
    return m


@pytest.mark.parametrize("rate, drop, stamp_jitter", [(30, 0.08, 1e-3), (120, 0.1, 1e-3), (500, 0.08, 4e-4),
                                                      (1000, 0.06, 2e-4)])
def test_dead_reckoning_is_found_with_dropped_samples_at_any_rate(rate, drop, stamp_jitter):
    """Seed 660 (500 Hz, 8 % dropped): 35 mm of IMU drift over 1.35-1.81 s were found only over
    1.72-1.79 s, its frames at 10 mm counted healthy; at 30 Hz (seed 699) not at all: a third difference
    below 2 um was the test, and a dropped sample or the motion's jerk at 30 Hz exceed it."""
    t, T_true, T, keep, t_true = _timed_stream(rate, 7, drop, stamp_jitter)
    _dead_reckon(t_true, T_true, T, 4.0, 4.6, 0.035)
    t, T = t[keep], T[keep]
    ft = np.arange(0.3, 11.8, 0.2)
    pri = prior_poses(_session(T, np.ones(len(t), bool), t, ft), PosesConfig())
    imu = [e for e in pri.events if e.kind == "imu"]
    assert imu and min(e.t_start for e in imu) < 4.1 and max(e.t_end for e in imu) > 4.55, pri.events
    inside = (ft > 4.1) & (ft < 4.6)
    assert pri.flags["frozen"][inside].all()
    assert not pri.flags["frozen"][(ft < 3.8) | (ft > 4.9)].any(), pri.events
    assert (pri.segment == 0).all(), pri.events


@pytest.mark.parametrize("rate", [30, 90, 250, 1000])
def test_jittered_streams_with_dropped_samples_read_as_optical(rate):
    """The relative smoothness test does not call the jitter dead reckoning (0.1 mm, 10 % dropped)."""
    for seed in range(3):
        t, _, T, keep, _ = _timed_stream(rate, seed, 0.1, 1e-3, jitter=0.0001)
        pri = prior_poses(_session(T[keep], np.ones(keep.sum(), bool), t[keep], np.arange(0.3, 11.8, 0.2)),
                          PosesConfig())
        assert not pri.events, (seed, pri.events)


@pytest.mark.parametrize("rate", [30, 60])
def test_a_jump_returning_just_before_a_loss_or_hold_is_one_jump(rate):
    """Seed 3027 (30 Hz): a 44 mm jump returned 0.44 s before a loss; steps within 1.5 fit windows of a
    hold or a loss were not looked for, so its return was missed and the frames after it were taken for
    the jump's offset (44 mm off their segment). The fits now stop at the loss instead."""
    t, _, T, _, _ = _timed_stream(rate, 3)
    valid = np.ones(len(t), bool)
    jump = (t >= 5.0) & (t < 5.7)
    T[jump, :3, 3] += [0.03, -0.03, 0.01]
    lost = (t >= 6.15) & (t < 6.8)
    valid[lost] = False
    T[lost] = np.nan
    held = (t >= 8.4) & (t < 8.9)             # a second jump returning 0.3 s before a hold
    T[(t >= 7.6) & (t < 8.1), :3, 3] += [0.0, 0.02, 0.02]
    T[held] = T[np.flatnonzero(held)[0] - 1]
    ft = np.arange(0.3, 11.8, 0.2)
    pri = prior_poses(_session(T, valid, t, ft), PosesConfig())
    assert sorted(e.kind for e in pri.events) == ["frozen", "jump", "jump", "loss"], pri.events
    assert (pri.segment[ft < 6.1] == 0).all() and (pri.segment[ft > 6.9] == 1).all()
    ok = pri.healthy
    d, _ = pose_error(pri.T_world_camera[ok], _path(ft[ok]))
    assert d[ft[ok] < 6.1].max() < 0.003, d


def test_an_edge_read_ahead_of_a_jump_is_not_paired_with_it():
    """Seed 3095 (60 Hz, 0.76 mm jitter): a 9 mm jump's onset tilted the line fit of an edge 0.16 s
    earlier, which read -7 mm and was paired with the onset as a jump; the real return was then an
    unreturned step and four frames of the jump were called healthy 9 mm off."""
    t, _, T, _, _ = _timed_stream(60, 11, jitter=0.00076)
    jump = (t >= 3.23) & (t < 4.04)
    T[jump, :3, 3] += [0.0, 0.0089, 0.0]
    ft = np.arange(0.3, 11.8, 0.2)
    pri = prior_poses(_session(T, np.ones(len(t), bool), t, ft), PosesConfig())
    jumps = [e for e in pri.events if e.kind in ("jump", "step")]
    assert len(jumps) == 1 and jumps[0].kind == "jump", pri.events
    assert abs(jumps[0].t_start - 3.22) < 0.03 and abs(jumps[0].t_end - 4.04) < 0.03, jumps
    assert (pri.segment == 0).all()


def test_a_frame_at_an_unreturned_steps_edge_is_flagged():
    """Seed 3017: a frame 0.002 s after a 34 mm step's last sample before it was interpolated across the
    step (35 mm off) and counted healthy in the segment before it."""
    t, _, T, _, _ = _timed_stream(60, 5)
    T[t >= 2.995, :3, 3] += [0.034, 0.0, 0.0]
    ft = np.array([1.0, 1.5, 2.0, 2.5, 2.99, 3.5, 4.0, 4.5])
    pri = prior_poses(_session(T, np.ones(len(t), bool), t, ft), PosesConfig())
    assert [e.kind for e in pri.events] == ["step"], pri.events
    assert pri.flags["jump"][4] and pri.healthy[[0, 1, 2, 3, 5, 6, 7]].all()


def test_with_a_reference_a_loss_ends_in_the_map_frame():
    """Poses relative to a used reference tracker (session.T_map_reference): the re-solve's change of
    frame is already out of the stream, so a step the stream still shows is the camera tracker's own:
    its offset is measured at the edge and removed up to the next loss (whose re-solve ends it) or the
    end, its frames flagged jump, and every frame stays in the map frame's segment 0 (seed 672: a
    43 mm step registration corrected with errors growing to 5.6 mm). Without the reference the same
    stream keeps one segment per loss and step, the stepped frames at their raw poses."""
    t, T_true, T, _, _ = _timed_stream(250, 4, t_end=14.0)
    valid = np.ones(len(t), bool)
    T[(t >= 2.0) & (t < 6.0), :3, 3] += [0.043, 0.0, 0.0]      # the camera's own step, until the loss
    lost = (t >= 6.0) & (t < 7.0)
    valid[lost] = False
    T[lost] = np.nan
    T[t >= 10.0, :3, 3] += [0.0, 0.02, 0.0]                    # a step after the loss
    ft = np.arange(0.5, 13.5, 0.2)
    sess = _session(T, valid, t, ft)
    plain = prior_poses(sess, PosesConfig())
    assert sorted(set(plain.segment.tolist())) == [0, 1, 2, 3]
    stepped = ((ft > 2.1) & (ft < 5.9)) | (ft > 10.1)
    truth = _path(ft)[:, :3, 3]
    assert np.linalg.norm(plain.T_world_camera[stepped, :3, 3] - truth[stepped], axis=1).min() > 0.015
    sess.T_map_reference = np.eye(4)
    pri = prior_poses(sess, PosesConfig())
    assert pri.referenced
    assert (pri.segment == 0).all() and not pri.flags["after_loss"].any()
    assert pri.flags["jump"][stepped].all() and not pri.flags["jump"][(ft > 7.1) & (ft < 9.9)].any()
    err = np.linalg.norm(pri.T_world_camera[:, :3, 3] - truth, axis=1)
    ok = ~pri.flags["invalid"]
    rms = lambda m: float(np.sqrt(np.mean(err[ok & m] ** 2)))
    assert rms(stepped) < rms(~stepped) + 0.0005, (rms(stepped), rms(~stepped))   # the jitter (0.9 mm) + the edge's error
    assert {e.kind for e in pri.events if e.t_start > 1.9} >= {"step", "loss"}


def test_a_gap_in_the_stream_is_not_dead_reckoning():
    """A gap without samples (the TUM slice's injected loss: 0.4 s, then a 15 mm bias) spans many nominal
    intervals: its third divided differences are tiny and once read as a smooth stretch, which hid the
    bias's step (the frames after it were segment 0, 15 mm off)."""
    t, _, T, _, _ = _timed_stream(100, 2, jitter=0.0002)
    keep = ~((t >= 5.0) & (t < 5.4))
    T[t >= 5.4, :3, 3] += [0.010, 0.008, -0.006]
    ft = np.arange(0.3, 11.8, 0.2)
    pri = prior_poses(_session(T[keep], np.ones(keep.sum(), bool), t[keep], ft), PosesConfig())
    assert not [e for e in pri.events if e.kind == "imu"], pri.events
    assert (pri.segment[ft > 5.5] == 1).all() and (pri.segment[ft < 4.9] == 0).all(), pri.events


def test_a_jump_near_the_threshold_with_one_edge_under_it_is_one_jump():
    """Seed 4089 (60 Hz, 0.7 mm jitter): a 4.9 mm jump read 4.3 mm at its onset and under the 4 mm
    threshold at its return: an unreturned step, its frames 4-6 mm off called healthy and the rest of the
    session a new segment. Its other edge is now looked for at a lower threshold."""
    t, _, T, _, _ = _timed_stream(250, 8, jitter=0.0003)
    jump = (t >= 4.0) & (t < 5.2)
    T[jump, :3, 3] += [0.0046, 0.0, 0.0]
    T[(t >= 5.2) & (t < 5.3), :3, 3] += [0.0010, 0.0, 0.0]     # the return in two parts: 3.6 mm, then 1.0
    ft = np.arange(0.3, 11.8, 0.2)
    pri = prior_poses(_session(T, np.ones(len(t), bool), t, ft), PosesConfig())
    assert [e.kind for e in pri.events if e.kind in ("jump", "step")] == ["jump"], pri.events
    assert (pri.segment == 0).all()
    inside = (ft > 4.05) & (ft < 5.15)
    assert pri.flags["jump"][inside].all()


def test_a_time_stamp_blip_inside_dead_reckoning_does_not_cut_it():
    """Seed 803 (1000 Hz, stamps jittered): one sample's stamp an interval off bends the third
    differences of its 3-4 windows by a fraction of the jitter; the 0.9 s IMU stretch was cut there, its
    last 55 ms (under the 60 ms minimum) dropped, and the snap back to the optical solution at its end
    was read as a 49 mm unreturned step: a segment for the rest of the session."""
    t, T_true, T, keep, t_true = _timed_stream(1000, 11, 0.06, 2e-4)
    _dead_reckon(t_true, T_true, T, 4.0, 4.6, 0.045)
    k = int(np.searchsorted(t_true, 4.555))
    T[k, :3, 3] += [0.0004, 0.0, 0.0]      # a blip of a third of the jitter's third differences
    t, T = t[keep], T[keep]
    ft = np.arange(0.3, 11.8, 0.2)
    pri = prior_poses(_session(T, np.ones(len(t), bool), t, ft), PosesConfig())
    imu = [e for e in pri.events if e.kind == "imu"]
    assert imu and max(e.t_end for e in imu) > 4.59, pri.events
    assert not [e for e in pri.events if e.kind in ("step", "jump")], pri.events
    assert (pri.segment == 0).all(), pri.events
