"""The camera's jitter at its frames (pipelines.reference.frame_shifts, smooth_priors): with a reference,
what is left after a loss is the camera tracker's own per-sample noise; local fits of its positions take
most of it off where the motion allows, and leave the frames at a fault alone."""
import numpy as np
import pytest
from scipy.signal import lfilter
from scipy.spatial.transform import Rotation

from scanmap.config import PosesConfig, ReferenceConfig
from scanmap.session import PoseStream

from pipelines.poses import analyse_stream
from pipelines.reference import frame_shifts


def _jitter(n: int, rate_hz: float, jitter_mm: float, seed: int) -> np.ndarray:
    """(n, 3) m: half white, half correlated over 20 ms (the simulator's model)."""
    rng = np.random.default_rng(seed)
    a = np.exp(-1.0 / (rate_hz * 0.02))
    corr = lfilter([1.0], [1.0, -a], rng.standard_normal((n, 3)) * np.sqrt(1 - a * a), axis=0)
    return np.sqrt(0.5) * (rng.standard_normal((n, 3)) + corr) * jitter_mm / 1000


def _walk(t: np.ndarray) -> np.ndarray:
    """(n, 3) m: a hand-held sweep, ~0.3 m/s."""
    return np.column_stack([0.4 * np.sin(0.7 * t), 0.25 * np.cos(0.5 * t), 1.5 + 0.05 * np.sin(1.3 * t)])


def _stream(t: np.ndarray, p: np.ndarray) -> PoseStream:
    T = np.tile(np.eye(4), (len(t), 1, 1))
    T[:, :3, :3] = Rotation.from_rotvec(np.column_stack([0.1 * np.sin(t), 0.2 * t, np.zeros_like(t)])).as_matrix()
    T[:, :3, 3] = p
    return PoseStream(t, T, np.ones(len(t), bool))


def _errors_mm(p_frames: np.ndarray, truth: PoseStream, t_frames: np.ndarray) -> np.ndarray:
    return 1000 * np.linalg.norm(p_frames - truth.at(t_frames)[0][:, :3, 3], axis=1)


def _raw(stream: PoseStream, t_frames: np.ndarray) -> np.ndarray:
    return stream.at(t_frames)[0][:, :3, 3]


def _smoothed(stream: PoseStream, t_frames: np.ndarray, cuts=(), cfg=None) -> tuple[np.ndarray, dict]:
    shift, info = frame_shifts(stream, t_frames, np.asarray(cuts, float), cfg or ReferenceConfig(), PosesConfig())
    return _raw(stream, t_frames) + shift, info


def _events(stream: PoseStream) -> list[tuple[str, float, float]]:
    return [(e.kind, round(e.t_start, 6), round(e.t_end, 6)) for e in analyse_stream(stream, PosesConfig())[1]]


def test_jitter_at_frames_is_reduced_but_at_faults():
    t = np.arange(0, 8, 1 / 250)
    truth = _stream(t, _walk(t))
    p = _walk(t) + _jitter(len(t), 250, 0.6, seed=3)
    p[(t >= 3.0) & (t < 3.6)] += [0.010, 0, 0]            # a returning jump of 10 mm
    held = (t >= 5.0) & (t < 5.2)                          # a hold: the position repeats
    p[held] = p[np.flatnonzero(held)[0] - 1]
    raw = _stream(t, p)
    assert [e[0] for e in _events(raw)] == ["jump", "hold"]
    t_frames = np.arange(0.3, 7.7, 0.245)
    out, info = _smoothed(raw, t_frames)
    assert info["frames_fitted"] > 20
    in_hold = (t_frames > 5.0) & (t_frames < 5.2)
    assert in_hold.any() and np.array_equal(out[in_hold], _raw(raw, t_frames[in_hold]))
    clean = ~((t_frames > 2.95) & (t_frames < 3.65)) & ~((t_frames > 4.95) & (t_frames < 5.25))
    e_raw, e_out = _errors_mm(_raw(raw, t_frames), truth, t_frames), _errors_mm(out, truth, t_frames)
    assert np.sqrt(np.mean(e_out[clean] ** 2)) < 0.65 * np.sqrt(np.mean(e_raw[clean] ** 2))
    assert np.sqrt(np.mean(e_out ** 2)) < np.sqrt(np.mean(e_raw ** 2))   # the jump's frames too (its own offset)


def test_a_motion_the_window_cannot_follow_is_not_smoothed_away():
    """A quick flick of 30 mm over ~80 ms at a frame: the wide fits cut the corner; the narrow ones
    (or the raw samples) are kept."""
    t = np.arange(0, 4, 1 / 250)
    clean_p = _walk(t) + np.outer(np.exp(-0.5 * ((t - 2.0) / 0.04) ** 2), [0.03, 0, 0])
    truth = _stream(t, clean_p)
    raw = _stream(t, clean_p + _jitter(len(t), 250, 0.3, seed=5))
    t_frames = np.array([1.95, 1.98, 2.0, 2.02, 2.05])
    out, _ = _smoothed(raw, t_frames)
    e_raw, e_out = _errors_mm(_raw(raw, t_frames), truth, t_frames), _errors_mm(out, truth, t_frames)
    assert e_out.max() < max(1.0, 1.2 * e_raw.max()), (e_raw, e_out)


def test_a_cut_is_not_smoothed_across():
    """Samples from a cut on (a change of tracking frame) are fitted apart from those before it."""
    t = np.arange(0, 4, 1 / 250)
    p = _walk(t) + _jitter(len(t), 250, 0.4, seed=7)
    p[t >= 2.0] += [0.003, 0.002, 0]          # a 3.6 mm offset the step test does not see (below 4 mm)
    raw = _stream(t, p)
    truth = _stream(t, _walk(t) + np.outer(t >= 2.0, [0.003, 0.002, 0]))
    t_frames = np.array([1.99, 2.004, 2.02])
    out, _ = _smoothed(raw, t_frames, [2.0])
    assert _errors_mm(out, truth, t_frames).max() < 1.2     # across the cut: 1.5 mm


def test_no_smoothing_when_off():
    t = np.arange(0, 2, 1 / 250)
    raw = _stream(t, _walk(t) + _jitter(len(t), 250, 0.4, seed=1))
    cfg = ReferenceConfig(camera_smooth_s=0.0)
    shift, info = frame_shifts(raw, np.array([0.5, 1.0]), np.array([]), cfg, PosesConfig())
    assert info["frames_fitted"] == 0 and not shift.any()


def test_real_hand_held_motion(shared_data):
    """TUM fr1_rpy's motion-capture trajectory (a real hand-held camera, 100 Hz) with the simulator's
    jitter added: at 0.5 mm the frames' error drops; at 0.2 mm (below the wider fits' motion error on
    this trajectory) it is not made worse (the mocap's own noise counts against the smoothed poses)."""
    p = shared_data / "tum_fr1_rpy"
    if not (p / "groundtruth.txt").exists():
        pytest.skip("no tum_fr1_rpy")
    g = np.loadtxt(p / "groundtruth.txt")
    t_frames = np.loadtxt(p / "depth.txt", usecols=0)
    t = g[:, 0]
    T = np.tile(np.eye(4), (len(t), 1, 1))
    T[:, :3, :3] = Rotation.from_quat(g[:, 4:8]).as_matrix()
    T[:, :3, 3] = g[:, 1:4]
    truth = PoseStream(t, T, np.ones(len(t), bool))
    rms = {}
    for jitter_mm in (0.2, 0.5):
        Tn = T.copy()
        Tn[:, :3, 3] += _jitter(len(t), 100, jitter_mm, seed=11)
        raw = PoseStream(t, Tn, truth.valid)
        out, _ = _smoothed(raw, t_frames)
        rms[jitter_mm] = [float(np.sqrt(np.mean(_errors_mm(p, truth, t_frames) ** 2))) for p in (_raw(raw, t_frames), out)]
    assert rms[0.5][1] < 0.8 * rms[0.5][0], rms
    assert rms[0.2][1] < 1.1 * rms[0.2][0], rms


def test_a_fault_the_poses_stage_misses_is_not_smoothed_in():
    """30 Hz: a dead-reckoned stretch (no jitter, drifting 25 mm), the snap back to the optical pose and
    a hold 0.45 s later, too close for the step test to look at the snap; the frames just after the
    snap keep their raw poses (as simulate --seed 699 --frames 40 --reference at t = 7.0 s: 0.36 mm
    raw, 3.76 mm when fitted across the snap)."""
    t = np.arange(0, 5, 1 / 30)
    truth_p = _walk(t)
    p = truth_p + _jitter(len(t), 30, 0.4, seed=2)
    imu = (t >= 2.0) & (t < 2.9)
    s = t[imu] - 2.0
    p[imu] = truth_p[imu] + np.outer(0.03 * s ** 2 + 0.002 * s ** 3, [1.0, 0.4, 0])
    held = (t >= 3.35) & (t < 3.8)
    p[held] = p[np.flatnonzero(held)[0] - 1]
    raw, truth = _stream(t, p), _stream(t, truth_p)
    assert "step" not in [e[0] for e in _events(raw)]
    t_frames = np.sort(np.r_[np.arange(0.2, 4.9, 0.25), 2.93, 2.97])
    out, _ = _smoothed(raw, t_frames)
    after = (t_frames > 2.9) & (t_frames < 3.0)
    e_raw = _errors_mm(_raw(raw, t_frames[after]), truth, t_frames[after])
    e_out = _errors_mm(out[after], truth, t_frames[after])
    assert e_out.max() < e_raw.max() + 0.3, (e_raw, e_out, _events(raw))


def test_smooth_priors_moves_only_healthy_frames_of_a_used_reference():
    from types import SimpleNamespace

    from scanmap.config import Config

    from pipelines.poses import PriorPoses
    from pipelines.reference import ReferenceAnalysis, ReferenceSegment, smooth_priors

    t = np.arange(0, 4, 1 / 250)
    raw = _stream(t, _walk(t) + _jitter(len(t), 250, 0.6, seed=9))
    t_frames = np.arange(0.5, 3.5, 0.25)
    m = len(t_frames)
    T = raw.at(t_frames)[0]
    flags = {k: np.zeros(m, bool) for k in ("invalid", "frozen", "jump", "after_loss")}
    flags["invalid"][2], flags["frozen"][5] = True, True
    priors = PriorPoses(t_frames, T, flags, np.zeros(m, int))
    seg = ReferenceSegment(0.0, 4.0, np.eye(4), 1000, 0.3, 0.01)
    session = SimpleNamespace(poses=raw)
    assert smooth_priors(priors, session, None, Config()) is priors
    assert smooth_priors(priors, session, ReferenceAnalysis(False, "moved", segments=[seg]), Config()) is priors
    analysis = ReferenceAnalysis(True, "", segments=[seg])
    out = smooth_priors(priors, session, analysis, Config())
    moved = np.linalg.norm(out.T_world_camera[:, :3, 3] - T[:, :3, 3], axis=1) > 0
    assert not moved[2] and not moved[5] and moved.sum() >= m - 4
    assert np.array_equal(out.T_world_camera[:, :3, :3], T[:, :3, :3])
    assert analysis.camera_smoothing["frames_fitted"] >= m - 2 and analysis.to_dict()["camera_smoothing"]
