import numpy as np
import pytest

from devices.simulator.path import make_path
from devices.simulator.scan import T_FIRST_FRAME, TRACKER_TAIL, random_hand_eye
from devices.simulator.scenes import make_scene
from devices.simulator import tracker as sim_tracker
from devices.simulator.tracker import FAMILY_LENGTHS, STEP_KINDS, FaultEvent, TrackerFaults, jitter_for_seed, plan_faults, timing_for_seed
from scanmap import geometry
from scanmap.errors import ScanmapError
from scanmap.session import PoseStream

RATE = 250.0


def _line(n=5000):
    t = np.arange(n) / RATE
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 0, 3] = 0.3 * t                 # walking along x at 0.3 m/s
    T[:, :3, :3] = geometry.exp_se3(np.c_[np.zeros((n, 3)), np.outer(0.1 * t, [0, 0, 1])])[:, :3, :3]
    return t, T


def test_plan_faults_modes():
    rng = np.random.default_rng(0)
    assert plan_faults("none", 0, 20, rng) == []
    jumps = plan_faults("jumps", 0, 20, rng)
    assert jumps and {e.type for e in jumps} == {"jump"}
    seen = set()
    for seed in range(30):
        ev = plan_faults("all", 0, 20, np.random.default_rng(seed))
        kinds = {e.type for e in ev}
        seen |= kinds
        assert {"frozen", "hold", "imu", "outlier", "loss", "drift"} <= kinds and kinds & {"jump", "step"}
        placed = [e for e in ev if e.type not in ("drift", "step")]
        for a, b in zip(placed, placed[1:]):
            assert a.t_end < b.t_start                 # no overlap
        for e in ev:
            assert 0 <= e.t_start and e.t_end <= 20
            if e.type == "jump":
                assert 3 <= e.magnitude_mm <= 60 and 0.02 <= e.t_end - e.t_start <= 3.0
            elif e.type == "loss":
                assert 3 <= e.magnitude_mm <= 30 and e.magnitude_deg <= 1.0
            elif e.type in FAMILY_LENGTHS:
                lo, hi = FAMILY_LENGTHS[e.type]
                assert lo <= e.t_end - e.t_start <= hi + 1e-3
    assert "step" in seen and "jump" in seen
    with pytest.raises(ScanmapError, match="fault mode"):
        plan_faults("sometimes", 0, 20, rng)


def test_timing_families():
    rates = {timing_for_seed(s)["rate_hz"] for s in range(40)}
    assert min(rates) == 30 and max(rates) == 1000
    t = np.arange(0, 4, 1 / 250)
    f = TrackerFaults([], 0.3, seed=1, stamp_jitter_s=5e-4, drop_share=0.1)
    ts, keep = f.stamps(t)
    assert np.all(np.diff(ts) > 0) and 0.8 < keep.mean() < 0.97
    assert 2e-4 < np.std(ts - t) < 1e-3


def test_jitter_level():
    t, T = _line()
    out, valid = TrackerFaults([], jitter_mm=0.5, seed=1).apply(t, T)
    err = np.linalg.norm(out[:, :3, 3] - T[:, :3, 3], axis=1) / np.sqrt(3)   # per-axis
    assert valid.all()
    assert 0.35e-3 < np.sqrt(np.mean(err ** 2)) < 0.65e-3
    assert 0.1 <= jitter_for_seed(3) <= 0.8


def test_faults_do_what_they_say():
    t, T = _line()
    ev = plan_faults("all", 0, t[-1], np.random.default_rng(5), position_at=lambda s: np.interp(s, t, T[:, 0, 3]) * np.array([1, 0, 0]))
    out, valid = TrackerFaults(ev, jitter_mm=0.0, seed=0).apply(t, T)
    d = np.linalg.norm(out[:, :3, 3] - T[:, :3, 3], axis=1)
    stepped = np.zeros(len(t), bool)
    for e in ev:
        stepped |= (e.type == "step") & (t >= e.t_start) & (t < e.t_end)
    for e in ev:
        inside = (t >= e.t_start) & (t < e.t_end)
        if e.type in ("jump", "outlier") and not stepped[inside].any():
            assert np.allclose(d[inside], e.magnitude_mm / 1000, atol=2e-4)
            assert valid[inside].all()
        elif e.type == "frozen":
            assert valid[inside].all()                     # the danger: frozen but valid
            assert np.allclose(out[inside], out[inside][0])
        elif e.type == "hold":                             # the position held, the gyro still turning
            assert valid[inside].all() and np.allclose(out[inside, :3, 3], out[inside][0, :3, 3])
            assert not np.allclose(out[inside, :3, :3], out[inside][0, :3, :3])
        elif e.type == "imu":                              # drifting without jitter, cm by the end
            assert valid[inside].all() and d[inside].max() > 0.005
        elif e.type == "loss":
            assert not valid[inside].any()
            after = np.flatnonzero(t >= e.t_end)
            # switching bias at the regain point, and it stays for the rest of the recording
            assert abs(d[after[0]] - e.magnitude_mm / 1000) < 0.5e-3
            B = np.asarray(e.T_offset)
            assert np.degrees(geometry.rotation_angle(B[:3, :3])) == pytest.approx(e.magnitude_deg, abs=1e-6)
    # before the first fault only jitter (zero here) and the slow warm-up drift (< 0.1 mm per second)
    first = min(e.t_start for e in ev if e.type != "drift")
    quiet = t < first
    assert quiet.any() and np.all(d[quiet] <= 1e-4 * t[quiet] / 1.2 + 1e-12)


def test_dead_reckoning_starts_from_the_solution_in_force():
    """An IMU stretch inside an unreturned step and after a loss's bias integrates from the last output,
    as a real tracker does: no snap to the truth at its start (seed 4073: a 43 mm snap inside a step,
    which the stream analysis paired with the step's onset as a jump)."""
    t, T = _line()
    T_step = geometry.make_T(np.eye(3), [0.0, 0.043, 0.0])
    B = geometry.make_T(np.eye(3), [0.02, 0.0, -0.01])
    ev = [FaultEvent("step", 2.0, 6.0, 43.0, 0.0, T_step.tolist()), FaultEvent("imu", 3.0, 3.8, 30.0, 0.0, np.eye(4).tolist()),
          FaultEvent("loss", 6.0, 6.5, 22.0, 0.0, B.tolist()), FaultEvent("imu", 8.0, 8.6, 30.0, 0.0, np.eye(4).tolist())]
    ev[1].T_offset = geometry.make_T(np.eye(3), [1.0, 0.0, 0.0]).tolist()
    ev[3].T_offset = ev[1].T_offset
    out, valid = TrackerFaults(ev, jitter_mm=0.0, seed=0).apply(t, T)
    for a, off in ((3.0, T_step[:3, 3]), (8.0, B[:3, 3])):
        i = int(np.searchsorted(t, a))
        # the first dead-reckoned samples carry the offset in force, not the truth
        assert np.allclose(out[i:i + 3, :3, 3] - T[i:i + 3, :3, 3], off, atol=2e-4)


def _steps_over_seeds(seeds, position_at):
    return [e for s in seeds for e in plan_faults("all", 0, 20, np.random.default_rng([s, 909]), position_at)
            if e.type == "step"]


def test_step_kinds_are_drawn_apart_from_every_other_draw(monkeypatch):
    """Each unreturned step is a change of frame or an offset about the tracker, about half each; the
    kind comes from its own stream, so the schedule (times, sizes, rotations) is the one drawn without kinds."""
    def at(s):
        return np.array([0.3 * s, 1.0, 1.2])
    seeds = range(40)
    steps = _steps_over_seeds(seeds, at)
    kinds = [e.step_kind for e in steps]
    assert set(kinds) == set(STEP_KINDS) and 0.3 < kinds.count("frame") / len(kinds) < 0.7, kinds
    monkeypatch.setattr(sim_tracker, "STEP_FRAME_SHARE", 0.0)      # every step "device": today's model
    for s in seeds:
        drawn = plan_faults("all", 0, 20, np.random.default_rng([s, 909]), at)
        device = plan_faults("all", 0, 20, np.random.default_rng([s, 909]), at)
        assert [(e.type, e.t_start, e.t_end, e.magnitude_mm) for e in drawn] == \
            [(e.type, e.t_start, e.t_end, e.magnitude_mm) for e in device]
        for e, d in zip(drawn, device):
            if e.step_kind == "frame":
                J, Td = np.asarray(e.T_offset), np.asarray(d.T_offset)
                assert np.allclose(J[:3, :3], Td[:3, :3], atol=1e-12)
                # the same jump at the tracker's position at the onset
                assert np.allclose(J[:3, :3] @ at(e.t_start) + J[:3, 3], at(e.t_start) + Td[:3, 3], atol=1e-12)
                assert np.allclose(e.pivot, at(e.t_start))
            else:
                assert e.to_dict() == d.to_dict()


def _relative(T):
    """Poses of (n,4,4) relative to the first: (n,4,4)."""
    return geometry.invert(T[:1]) @ T


def test_a_frame_step_keeps_relative_poses_rigid_and_a_device_step_does_not():
    """Inside a "frame" step the relative poses are the true ones (a rigid change of frame); inside a
    "device" step the step's rotation turns the orientation but not the walk, so the walk seen from the
    tracker turns by it (by up to rotation x distance walked). Both jump by magnitude_mm at the onset."""
    t, T = _line()
    def at(s):
        return np.interp(s, t, T[:, 0, 3]) * np.array([1.0, 0, 0])
    checked = {"frame": 0, "device": 0}
    for e in _steps_over_seeds(range(12), at):
        ev = FaultEvent(**e.to_dict())          # as faults.json stores it and reads it back
        out, _ = TrackerFaults([ev], jitter_mm=0.0).apply(t, T)
        inside = (t >= ev.t_start) & (t < ev.t_end)
        i = int(np.argmax(inside))
        assert abs(1000 * np.linalg.norm(out[i, :3, 3] - T[i, :3, 3]) - ev.magnitude_mm) < 0.05
        bend = np.abs(_relative(out[inside]) - _relative(T[inside])).max()
        if ev.step_kind == "frame":
            assert bend < 1e-9, (ev.magnitude_deg, bend)
        else:
            # the walk is turned by the step's rotation in the tracker's relative frame: |(R_J^T - I) dp|
            dp = T[inside, :3, 3] - T[inside][0, :3, 3]
            R_J = np.asarray(ev.T_offset)[:3, :3]
            expected = np.linalg.norm(dp @ R_J - dp, axis=1)
            got = np.linalg.norm(_relative(out[inside])[:, :3, 3] - _relative(T[inside])[:, :3, 3], axis=1)
            assert np.allclose(got, expected, atol=1e-9)
            if expected.max() < 1e-4:
                continue                    # too little rotation across the walk to call it bent
            assert bend > 1e-4
        checked[ev.step_kind] += 1
    assert min(checked.values()) >= 2, checked
    print("steps checked per kind", checked)
    legacy = FaultEvent(**{k: v for k, v in e.to_dict().items() if k not in ("step_kind", "pivot")})
    assert legacy.step_kind == ""           # an older faults.json: read as the device model


def test_streaming_in_chunks_equals_one_call():
    t, T = _line()
    ev = plan_faults("all", 0, t[-1], np.random.default_rng(2))
    a, va = TrackerFaults(ev, 0.4, seed=9).apply(t, T)
    live = TrackerFaults(ev, 0.4, seed=9)
    parts = [live.apply(t[i:i + 97], T[i:i + 97]) for i in range(0, len(t), 97)]
    assert np.array_equal(a, np.concatenate([p[0] for p in parts]))
    assert np.array_equal(va, np.concatenate([p[1] for p in parts]))


def _tracker_only_pose_errors(seed: int, mode: str, frames: int = 80):
    sc = make_scene(seed)
    t_f = T_FIRST_FRAME + np.arange(frames) / 5.0
    t_end = t_f[-1] + TRACKER_TAIL
    path = make_path(seed, sc.obstacle_radius, sc.half_extent, 0.0, t_end)
    T_tracker_camera = random_hand_eye(seed)
    T_camera_tracker = geometry.invert(T_tracker_camera)
    t = np.arange(0, t_end + 1e-9, 1 / RATE)
    T_true = path.poses(t) @ T_camera_tracker
    ev = plan_faults(mode, 0, t[-1], np.random.default_rng([seed, 909]),
                     lambda s: (path.poses(np.array([s])) @ T_camera_tracker)[0, :3, 3])
    out, valid = TrackerFaults(ev, jitter_for_seed(seed), seed=seed).apply(t, T_true)
    Tq, ok = PoseStream(t, out, valid).at(t_f)
    dist, ang = geometry.pose_error(path.poses(t_f)[ok], (Tq @ T_tracker_camera)[ok])
    return dist * 1000, np.degrees(ang)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_realism_of_tracker_only_errors(seed):
    """Tracker-only camera poses under all faults land near the figures seen on real Lighthouse data
    (RMSE ~20 mm, max > 100 mm, rotation ~0.2 deg); without faults only jitter remains."""
    d, a = _tracker_only_pose_errors(seed, "all")
    assert 5 < np.sqrt(np.mean(d ** 2)) < 150      # holds at walking speed: tens of cm
    assert d.max() > 20
    assert 0.02 < a.mean() < 0.8
    d0, a0 = _tracker_only_pose_errors(seed, "none")
    assert np.sqrt(np.mean(d0 ** 2)) < 2.5 and a0.mean() < 0.08


def test_long_streams_lose_tracking_repeatedly_without_accumulating_bias():
    t = np.arange(0, 300, 1 / RATE)
    T = np.tile(np.eye(4), (len(t), 1, 1))
    ev = plan_faults("all", 0, t[-1], np.random.default_rng(4), position_at=lambda s: np.zeros(3))
    ev = [e for e in ev if e.type != "drift"]          # the warm-up drift would add its own millimetres
    losses = [e for e in ev if e.type == "loss"]
    assert len(losses) >= 4
    out, valid = TrackerFaults(ev, jitter_mm=0.0).apply(t, T)
    last = losses[-1]
    after = (t >= last.t_end) & ~np.any([(t >= e.t_start) & (t < e.t_end) for e in ev], axis=0)
    # only the last loss's bias is in effect at the pivot, not a sum of five
    d = np.linalg.norm(out[after, :3, 3], axis=1)
    assert np.allclose(d, last.magnitude_mm / 1000, atol=1e-6)
