"""pipelines.reference: camera poses relative to a static reference tracker (issue 20)."""
import numpy as np
import pytest

from scanmap import geometry
from scanmap.config import Config, ReferenceConfig, SimulatorConfig
from scanmap.session import PoseStream
from scipy.spatial.transform import Rotation

from devices.simulator.reference import reference_stream
from devices.simulator.scan import make_rig
from pipelines.reference import analyse_reference, relative_stream, robust_pose

RATE = 250.0


def _walk(t):
    """T_world_tracker of a camera walking round the cell."""
    T = np.tile(np.eye(4), (len(t), 1, 1))
    T[:, 0, 3], T[:, 1, 3], T[:, 2, 3] = 1.5 * np.cos(0.3 * t), 1.0 * np.sin(0.3 * t), 1.3
    T[:, :3, :3] = Rotation.from_rotvec(np.outer(0.3 * t, [0, 0, 1])).as_matrix()
    return T


def _bias(mm=20.0, deg=0.8, seed=0):
    rng = np.random.default_rng(seed)
    v, w = rng.normal(size=3), rng.normal(size=3)
    return geometry.make_T(Rotation.from_rotvec(w / np.linalg.norm(w) * np.deg2rad(deg)).as_matrix(),
                           v / np.linalg.norm(v) * mm / 1000)


def _streams(change_at=6.0, loss=(5.0, 6.0), push_mm=0.0, jitter_mm=0.3, seed=1):
    """Camera and reference streams of 12 s sharing a change of frame at `change_at`."""
    rng = np.random.default_rng(seed)
    t = np.arange(0, 12, 1 / RATE)
    T_world_ref = geometry.make_T(Rotation.from_rotvec([0.3, -0.2, 1.0]).as_matrix(), [-3.0, 2.5, 1.6])
    B = np.where((t >= change_at)[:, None, None], _bias(seed=seed), np.eye(4))
    cam = B @ _walk(t)
    ref = B @ np.tile(T_world_ref, (len(t), 1, 1))
    if push_mm:
        s = np.clip((t - 8.0) / 1.0, 0, 1)
        ref[:, 0, 3] += s * push_mm / 1000
    for T in (cam, ref):
        T[:, :3, 3] += rng.normal(0, jitter_mm / 1000, (len(t), 3))
    valid = np.ones(len(t), bool)
    if loss is not None:
        valid[(t >= loss[0]) & (t < loss[1])] = False
    truth = _walk(t)
    return PoseStream(t, cam, valid), PoseStream(t, ref, np.ones(len(t), bool)), truth


def test_robust_pose_ignores_outliers():
    T = np.tile(geometry.make_T(np.eye(3), [1.0, 2.0, 3.0]), (200, 1, 1))
    T[:, :3, 3] += np.random.default_rng(0).normal(0, 3e-4, (200, 3))
    T[:20, :3, 3] += 0.02                     # a jump left in the stretch
    T_est, inl, noise, _ = robust_pose(T, 0.002)
    assert np.linalg.norm(T_est[:3, 3] - [1, 2, 3]) < 1e-4 and not inl[:20].any()
    assert 0.3 < 1000 * noise < 0.8           # 3D RMS of 0.3 mm per axis


def test_switching_bias_at_a_loss_cancels():
    cam, ref, truth = _streams()
    a = analyse_reference(ref, cam, ReferenceConfig(), t_first=1.0)
    assert a.used, a.reason
    assert len(a.segments) == 2 and a.segments[1].cause == "camera loss"
    assert a.segments[1].change_mm > 15
    rel = relative_stream(cam, a)
    err = np.linalg.norm(rel.positions - truth[:, :3, 3], axis=1)[cam.valid]
    raw = np.linalg.norm(cam.positions - truth[:, :3, 3], axis=1)[cam.valid]
    assert np.percentile(err, 99) < 1.5e-3 and raw.max() > 0.015


def test_resolve_while_the_camera_tracks_is_seen_as_its_step():
    cam, ref, truth = _streams(change_at=6.0, loss=None)
    a = analyse_reference(ref, cam, ReferenceConfig(), t_first=1.0)
    assert a.used, a.reason
    assert [s.cause for s in a.segments[1:]] == ["camera step"]
    assert abs(a.segments[1].t_change - 6.0) < 0.01
    rel = relative_stream(cam, a)
    after = cam.t > 6.05
    assert np.percentile(np.linalg.norm(rel.positions - truth[:, :3, 3], axis=1)[after], 99) < 1.5e-3


@pytest.mark.parametrize("push_mm", [3.0, 10.0])
def test_moving_reference_is_reported_and_not_used(push_mm):
    cam, ref, _ = _streams(push_mm=push_mm)
    a = analyse_reference(ref, cam, ReferenceConfig(), t_first=1.0)
    assert not a.used and "moved" in a.reason and a.moved_mm > 1.0


def test_slow_push_over_a_whole_short_segment_is_a_move():
    """A segment of 2 s (after a loss) during all of which the reference slides 2.5 mm: every window
    differs from the next by the push, so their own scatter would hide it; the jitter (0.3 mm) does not."""
    cam, ref, _ = _streams(change_at=10.0, loss=(9.5, 10.0))
    T = ref.T_tracking_tracker.copy()
    T[:, 0, 3] += np.clip((ref.t - 10.0) / 2.0, 0, 1) * 0.0025
    a = analyse_reference(PoseStream(ref.t, T, ref.valid), cam, ReferenceConfig(), t_first=1.0)
    assert not a.used and "moved" in a.reason and a.segments[-1].moved_mm > 1.5
    assert a.segments[-1].move_tol_mm < 1.5
    static = analyse_reference(ref, cam, ReferenceConfig(), t_first=1.0)
    assert static.used, static.reason


def test_push_beyond_the_pose_outliers_is_a_move():
    """A push of 5 mm in 0.4 s (too smooth for the step test) early in a segment: the samples before it
    are outliers of the segment's pose; the motion test still sees them."""
    cam, ref, _ = _streams()
    T = ref.T_tracking_tracker.copy()
    T[:, 1, 3] += np.clip((ref.t - 7.0) / 0.4, 0, 1) * 0.005
    a = analyse_reference(PoseStream(ref.t, T, ref.valid), cam, ReferenceConfig(), t_first=1.0)
    assert not a.used and "moved" in a.reason and a.segments[-1].moved_mm > 4.0


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_push_straddling_a_resolve_is_a_move(seed):
    """A 4 mm push over 0.8 s across the camera's regain (where the re-solve changes the frame): each
    segment holds half of it, under its own tolerance, and the change estimated from the two segments'
    means takes the step between them (simulator seeds 7 and 12 at 12 frames were used). Continuous
    across the regain, the push steps back there once the later samples are brought into the earlier
    frame. A resting reference with the same change of frame is used."""
    cam, ref, _ = _streams(change_at=6.0, loss=(5.0, 6.0), seed=seed)
    T = ref.T_tracking_tracker.copy()
    T[:, 2, 3] += np.clip((ref.t - 5.6) / 0.8, 0, 1) * 0.004
    a = analyse_reference(PoseStream(ref.t, T, ref.valid), cam, ReferenceConfig(), t_first=1.0)
    assert not a.used and "across the change of frame" in a.reason, a.reason
    assert max(s.moved_mm - s.move_tol_mm for s in a.segments) < 0     # neither segment alone sees it
    static = analyse_reference(ref, cam, ReferenceConfig(), t_first=1.0)
    assert static.used and len(static.segments) == 2, static.reason


def test_knocked_reference_without_a_camera_event_is_not_used():
    cam, ref, _ = _streams(loss=None, change_at=1e9)
    T = ref.T_tracking_tracker.copy()
    T[ref.t >= 7.0, :3, 3] += [0.004, 0.0, 0.0]          # knocked 4 mm; the camera tracked on
    a = analyse_reference(PoseStream(ref.t, T, ref.valid), cam, ReferenceConfig(), t_first=1.0)
    assert not a.used and "kept its frame" in a.reason


def test_reference_jumps_and_losses_are_found_and_skipped():
    cam, ref, truth = _streams()
    T, valid = ref.T_tracking_tracker.copy(), ref.valid.copy()
    T[(ref.t > 2.0) & (ref.t < 2.6), :3, 3] += [0.0, 0.015, 0.0]      # a returning jump
    valid[(ref.t > 9.0) & (ref.t < 9.5)] = False                      # an occlusion of its own
    a = analyse_reference(PoseStream(ref.t, T, valid), cam, ReferenceConfig(), t_first=1.0)
    assert a.used, a.reason
    assert [e.kind for e in a.events].count("jump") == 1 and [e.kind for e in a.events].count("loss") == 1
    assert len(a.segments) == 2                    # its own loss is no change of frame
    rel = relative_stream(cam, a)
    assert np.percentile(np.linalg.norm(rel.positions - truth[:, :3, 3], axis=1)[cam.valid], 99) < 1.5e-3


@pytest.mark.parametrize("seed", [3, 11])
def test_simulated_reference_cancels_the_switching_bias(seed):
    """The simulator's streams (no rendering): right after each loss the relative pose is within 2 mm
    where the camera's tracker has no fault of its own; the raw stream is off by the bias."""
    rig = make_rig(SimulatorConfig(seed=seed, frames=40, reference=True))
    t = rig.t_tracker
    T_true = rig.true_tracker(t)
    T, v = rig.tracker.apply(t, T_true)
    cam = PoseStream(t, T, v)
    ref = PoseStream(*reference_stream(rig.reference, t))
    a = analyse_reference(ref, cam, Config().reference, float(rig.t_frames[0]))
    assert a.used, a.reason
    rel = relative_stream(cam, a)
    own = np.zeros(len(t), bool)
    for e in rig.events:
        if e.type in ("jump", "step", "frozen", "hold", "imu", "outlier"):
            own |= (t >= e.t_start - 0.05) & (t < e.t_end + 0.05)
    drift = next(e for e in rig.events if e.type == "drift")
    for e in (e for e in rig.events if e.type == "loss"):
        m = (t >= e.t_end) & (t < e.t_end + 0.5) & v & ~own
        err = np.linalg.norm(rel.positions[m] - T_true[m, :3, 3], axis=1)
        raw = np.linalg.norm(cam.positions[m] - T_true[m, :3, 3], axis=1)
        # the camera tracker's own warm-up drift is not the reference's to cancel
        allowed = 2e-3 + drift.magnitude_mm / 1000 * e.t_end / 60
        assert np.median(err) < allowed and np.median(raw) > 2 * np.median(err)


def test_the_move_threshold_follows_the_smoothed_positions_measured_noise():
    """A 60 Hz reference with 0.8 mm of white jitter a sample: its 1 s window medians scatter by ~0.2 mm,
    which the threshold measures (each window's halves); the per-sample jitter (1.4 mm, 3D) and a model
    that took one sample in five as independent (2.4 mm) hid a push of 1.5 mm."""
    rate, rng = 60.0, np.random.default_rng(7)
    t = np.arange(0, 18, 1 / rate)
    T_world_ref = geometry.make_T(Rotation.from_rotvec([0.3, -0.2, 1.0]).as_matrix(), [-3.0, 2.5, 1.6])
    ref = np.tile(T_world_ref, (len(t), 1, 1))
    ref[:, :3, 3] += rng.normal(0, 0.0008, (len(t), 3))
    cam = _walk(t)
    cam[:, :3, 3] += rng.normal(0, 0.0003, (len(t), 3))
    valid = np.ones(len(t), bool)
    still = analyse_reference(PoseStream(t, ref, valid), PoseStream(t, cam, valid), ReferenceConfig(), t_first=1.0)
    assert still.used, still.reason
    assert still.jitter_mm > 1.2 and max(s.move_tol_mm for s in still.segments) < 1.3
    pushed = ref.copy()
    pushed[:, 1, 3] += np.clip((t - 8.0) / 1.0, 0, 1) * 0.0015
    a = analyse_reference(PoseStream(t, pushed, valid), PoseStream(t, cam, valid), ReferenceConfig(), t_first=1.0)
    assert not a.used and "moved" in a.reason
