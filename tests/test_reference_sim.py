"""The simulator's reference tracker (devices/simulator/reference.py, `simulate --reference`)."""
import numpy as np

from scanmap import geometry
from scanmap.config import SimulatorConfig

from devices.simulator.reference import reference_stream
from devices.simulator.scan import make_rig
from devices.simulator.tracker import frame_biases


def test_reference_sees_the_cameras_switching_bias():
    rig = make_rig(SimulatorConfig(seed=5, frames=40, reference=True))
    ref = rig.reference
    t = rig.t_tracker
    losses = [e for e in rig.events if e.type == "loss"]
    assert losses
    B = frame_biases(rig.events, t)
    assert np.allclose(B[t < losses[0].t_end], np.eye(4))
    assert np.allclose(B[t >= losses[-1].t_end], losses[-1].T_offset)
    ts, T, valid = reference_stream(ref, t)
    assert len(ts) == len(T) == len(valid) and np.all(np.diff(ts) > 0)
    jumps = [e for e in ref.events if e.type in ("jump", "loss")]
    quiet = valid.copy()
    for e in jumps:
        quiet &= ~((ts >= e.t_start - 0.05) & (ts < e.t_end + 0.05))
    # the relative pose of the reference to itself undone by the shared bias: what the truth says, within jitter
    T_world = geometry.invert(frame_biases(rig.events, ts)) @ T
    dev = np.linalg.norm(T_world[quiet, :3, 3] - ref.T_world_reference[:3, 3], axis=1)
    assert np.median(dev) < 2e-3 * ref.jitter_mm
    after = quiet & (ts >= losses[0].t_end)
    moved = np.linalg.norm(T[after, :3, 3] - ref.T_world_reference[:3, 3], axis=1)
    assert np.median(moved) > 1e-3                      # the bias reaches the reference


def test_reference_is_reproducible_and_inside_the_cell():
    a = make_rig(SimulatorConfig(seed=7, frames=20, reference=True)).reference
    b = make_rig(SimulatorConfig(seed=7, frames=20, reference=True)).reference
    assert np.allclose(a.T_world_reference, b.T_world_reference) and a.jitter_mm == b.jitter_mm
    rig = make_rig(SimulatorConfig(seed=7, frames=20, reference=True))
    assert np.all(np.abs(a.T_world_reference[:2, 3]) < np.asarray(rig.scene.half_extent))
    assert 1.0 <= a.T_world_reference[2, 3] <= 2.0
    assert make_rig(SimulatorConfig(seed=7, frames=20)).reference is None


def test_pushed_reference_truth():
    rig = make_rig(SimulatorConfig(seed=2, frames=40, reference=True, reference_moves_mm=5.0))
    push = rig.reference.push
    T = rig.reference.true_poses(np.array([push["t_start"] - 0.1, push["t_end"] + 0.1]))
    assert abs(1000 * np.linalg.norm(T[1, :3, 3] - T[0, :3, 3]) - 5.0) < 1e-6
    for e in (e for e in rig.events if e.type == "loss"):
        assert push["t_end"] < e.t_start or push["t_start"] > e.t_end    # pushed while it tracks

