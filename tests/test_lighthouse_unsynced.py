"""LH2 sweeps from bare light pulses with no sync: the rotor period and phase recovered from the pulses."""
from __future__ import annotations

import numpy as np
import pytest

from devices.lighthouse import lh2
from devices.lighthouse.model import TrackedObject, object_from_config
from devices.lighthouse.offline import solve_file, stations_from_capture
from devices.lighthouse.pcap import replay_pcap
from devices.lighthouse.replay import measurements_from_stream
from devices.lighthouse.solver import solve_measurements
from devices.lighthouse.unsynced import measurements_from_bare_pulses, recover_sweeps, unwrap_ticks

CH = 15
PERIOD = lh2.TICK_HZ / lh2.CHANNEL_HZ[CH]


def _object() -> TrackedObject:
    rng = np.random.default_rng(11)
    d = rng.normal(size=(14, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return TrackedObject("SIM", "SIM", 0.07 * d, d, np.eye(4))


def _pulses(obj: TrackedObject, p_lh: np.ndarray, seconds: float, rng, ppm: float = -30.0):
    """Bare pulses (host s, raw sensor, length, 32-bit start tick) of a still object at `p_lh` (station
    frame) and the true (plane, angle) of each, from the ideal LH2 model; the device clock `ppm` off."""
    period = PERIOD * (1 + ppm * 1e-6)
    turns = np.arange(int(seconds * lh2.TICK_HZ / period))[:, None]
    pts = obj.points + p_lh
    out, truth = [], []
    for axis in (0, 1):
        a = lh2.reproject_axis(pts, np.zeros(7), axis)
        ph = a + (2 if axis == 0 else 4) * np.pi / 3
        t = 123_456_789.0 + (turns + ph / (2 * np.pi)) * period + rng.normal(0, 20, (len(turns), len(pts)))
        length = rng.integers(60, 500, t.shape)
        start = np.floor(t - length / 2)
        sensor = np.broadcast_to(np.arange(len(pts)), t.shape)
        out.append(np.stack([start / lh2.TICK_HZ + 0.003, sensor, length, np.mod(start, 1 << 32)], -1).reshape(-1, 4))
        truth.append(np.stack([np.full(t.shape, axis), np.broadcast_to(a, t.shape)], -1).reshape(-1, 2))
    rows, truth = np.concatenate(out), np.concatenate(truth)
    order = np.argsort(rows[:, 0], kind="stable")            # arrival order
    return rows[order], truth[order]


@pytest.mark.parametrize("p_lh,flipped", [((0.3, 0.4, -2.2), False), ((0.3, 1.7, -1.4), True)])
def test_phase_and_plane_order_are_recovered(p_lh, flipped):
    """A still object in front of the station, low (the short gap is plane 0 -> 1) and at ~50 deg of
    elevation (the short gap is plane 1 -> 0): every crossing gets its plane, and its angle up to one
    shift common to all (the azimuth gauge)."""
    obj = _object()
    rng = np.random.default_rng(5)
    light, truth = _pulses(obj, np.array(p_lh), 2.0, rng)
    a0 = lh2.reproject_axis(obj.points + p_lh, np.zeros(7), 0)
    a1 = lh2.reproject_axis(obj.points + p_lh, np.zeros(7), 1)
    assert (np.median(a1 - a0) > np.pi / 3) == flipped          # the case the parameters mean
    meas, station, rec = measurements_from_bare_pulses(light, obj)
    assert rec.channel == CH and abs(rec.ppm_off + 30) < 5
    # every crossing is kept; a sensor's crossings keep their order: match them per sensor in time
    assert len(meas[0]) == len(light)
    plane_true, ang_true = truth[np.lexsort((light[:, 0], light[:, 1]))].T
    k = np.lexsort((meas[0], meas[2]))
    assert np.array_equal(meas[3][k], plane_true.astype(int))
    shift = meas[4][k] - ang_true
    assert np.std(shift) < 2e-4 and np.abs(shift - np.median(shift)).max() < 1.5e-3
    sol = solve_measurements(obj, [station], *meas)
    assert sol.valid.mean() > 0.95
    # the gauge is a turn about the rotor axis: distance and height from the station are kept
    p = np.median(sol.T_world_obj[sol.valid, :3, 3], axis=0)
    assert abs(np.linalg.norm(p) - np.linalg.norm(p_lh)) < 0.003 and abs(p[1] - p_lh[1]) < 0.003


def test_pulses_that_repeat_like_no_rotor_give_nothing():
    rng = np.random.default_rng(2)
    t = np.sort(rng.uniform(0, 48e6 * 3, 3000))
    assert recover_sweeps(t, rng.integers(0, 10, len(t))) is None
    assert recover_sweeps(np.zeros(0), np.zeros(0, int)) is None


def test_unwrap_ticks_crosses_the_32_bit_wrap():
    ts = np.array([(1 << 32) - 200, (1 << 32) - 100, 50, 40, 300]) % (1 << 32)
    assert np.array_equal(unwrap_ticks(ts) - ((1 << 32) - 200), [0, 100, 250, 240, 500])


def test_real_capture_without_its_syncs_solves_like_with_them(lh):
    """The wired 2018 tracker's LH2 capture with its sync words thrown away: the recovered sweeps give
    the poses the syncs give, turned about the station's rotor axis by one angle."""
    cap = replay_pcap(lh / "tracker-gen2-wired-buttons.pcap.gz")
    d = next(x for x in cap.devices.values() if x.lh2_sweep)
    obj = object_from_config(d.name, d.config)
    stations, _ = stations_from_capture(d)
    world = next(b for b in stations if b.T_world_lh is not None)
    sw = np.asarray(d.lh2_sweep, float)
    m = sw[:, 1] == world.channel
    light = np.c_[sw[m, 0], sw[m, 2], np.zeros(m.sum()), np.mod(sw[m, 3], 1 << 32)]
    meas, station, rec = measurements_from_bare_pulses(light, obj)
    assert rec.channel == world.channel and abs(rec.ppm_off) < 100
    ref = solve_measurements(obj, stations, *measurements_from_stream(d, stations, obj))
    sol = solve_measurements(obj, [station], *meas)
    assert sol.valid.mean() > ref.valid.mean() - 0.03
    pr, ps = ref.T_world_obj[ref.valid, :3, 3], sol.T_world_obj[sol.valid, :3, 3]
    i = np.clip(np.searchsorted(ref.t[ref.valid], sol.t[sol.valid]), 1, len(pr) - 1)
    near = np.abs(ref.t[ref.valid][i] - sol.t[sol.valid]) < 0.011
    a, b = pr[i[near]], ps[near]
    assert len(a) > 100
    daz = np.arctan2(a[:, 0], -a[:, 2]) - np.arctan2(b[:, 0], -b[:, 2])
    assert np.std(daz) < 1e-3
    c, s = np.cos(np.median(daz)), np.sin(np.median(daz))
    R_y = np.array([[c, 0, -s], [0, 1, 0], [s, 0, c]])
    err = np.linalg.norm(a - b @ R_y.T, axis=1)
    assert np.median(err) < 0.002 and np.percentile(err, 90) < 0.01


def test_first_generation_tracker_capture_is_solved(lh):
    """tracker-gen1-wired-buttons: a 2017 tracker (report 0x21 pulses) in front of an LH2 station."""
    res = solve_file(f"pcap://{lh / 'tracker-gen1-wired-buttons.pcap.gz'}")
    assert len(res.devices) == 1
    d = res.devices[0]
    assert any("without sync" in w for w in res.warnings)
    assert d.sol.valid.mean() > 0.9 and np.nanmedian(d.sol.rms_rad[d.sol.valid]) < 1e-3
    p = d.sol.T_world_obj[d.sol.valid, :3, 3]
    assert np.percentile(np.linalg.norm(p - np.median(p, 0), axis=1), 90) < 0.02    # it lies still
