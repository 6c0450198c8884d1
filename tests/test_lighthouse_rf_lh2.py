"""Lighthouse 2 through the Watchman RF dongle (raw mode 1): a moving controller's light and IMU re-encoded as an RF
capture over a lossy radio (`watchman_lh2_synth`), solved through the `pcap://` path and checked against the wired
solve of the same device and the recording's reference."""
from __future__ import annotations

import numpy as np
import pytest

from devices.lighthouse.imu import RunningClock, device_to_host_time
from devices.lighthouse.reports import decode_lh2_words, decode_rf
from devices.lighthouse.watchman import decode_payload

from watchman_lh1_synth import imu_payload, subpacket
from watchman_lh2_synth import (MAX_PAYLOAD, PACKET_S, agreement, calibration_with_poses, light_bytes, rf_capture_of,
                                sweep_word, sync_word)

HOST_OFFSET = 100.0
REC = "haagh-tracking.rec.gz"
# drawn once (random.SystemRandom) for the test; the bounds below hold on 40 other fresh draws (bench_lighthouse_rf.py:
# share 94.1-94.8 %, against the wired solve median 0.44-1.31 mm, p95 2.7-7.0 mm, median 0.05-0.73 deg)
SEEDS = (44670245, 1142356791, 909373971)
# the wired light solve against itself with its 20 ms cycles shifted in phase differs by 1.45 / 9.2 mm, 0.70 deg
# (median / p95 / median): the per-cycle scatter of a controller swung at up to 2.8 m/s, which RF's lost packets
# shift as a phase does; the bounds are that scatter, with a third more
MEDIAN_MM, P95_MM, MEDIAN_DEG = 2.0, 12.0, 1.0


def test_words_and_imu_round_trip_through_the_documented_layout():
    rng = np.random.default_rng(5)
    for _ in range(200):
        n = int(rng.integers(1, 7))
        ch = np.sort(rng.choice([0, 2, 8, 15], n))
        kinds = rng.random(n) < 0.2
        t24 = rng.integers(0, 1 << 24, n)
        sensor, half, ootx, gen = rng.integers(0, 32, n), rng.integers(0, 2, n), rng.integers(0, 2, n), rng.integers(0, 2, n)
        words = [sync_word(int(t), int(o), int(g)) if k else sweep_word(int(t), int(s), int(h))
                 for k, t, s, h, o, g in zip(kinds, t24, sensor, half, ootx, gen)]
        lb, used = light_bytes(ch, words, MAX_PAYLOAD - 1)
        ev, left = decode_lh2_words(lb, strict_channel=True)
        assert left == 0 and len(ev) == used >= 1
        for e, k, c, t, s, h, o, g in zip(ev, kinds, ch, t24, sensor, half, ootx, gen):
            assert (e.kind, e.channel, e.time24) == ("sync" if k else "sweep", c, t)
            assert (e.ootx, e.gen) == (o, g) if k else (e.sensor, e.half_clock) == (s, h)
    # an IMU sample and two words in one packet: the sample's time keeps bits 8..31 of the clock
    tc = 0x9A3B_C400
    lb, used = light_bytes([8, 8, 8], [sweep_word(tc & 0xFFFFFF, 3, 1)] * 3, MAX_PAYLOAD - 14)
    (t16, payload), = decode_rf(b"\x23" + subpacket(tc, bytes([0x90]) + imu_payload(tc, (1, 2, 3), (4, 5, 6))[1:] + lb))
    w = decode_payload(t16, payload)
    assert used == 2 and w.problem == "" and w.imu == (tc, 1, 2, 3, 4, 5, 6)
    assert [(e.channel, e.sensor, e.time24) for e in decode_lh2_words(w.light, strict_channel=True)[0]] == [(8, 3, tc & 0xFFFFFF)] * 2


def test_the_running_clock_maps_parts_as_the_whole_and_finds_the_least_delay():
    """Light delayed 0-47 ms (queued in the tracker, as over RF): each hit is put on its device time plus the
    least delay seen so far, within 0.5 ms of it after 1 s, and a stream mapped in parts gets the same floats."""
    rng = np.random.default_rng(2)
    ticks = np.sort(rng.integers(0, 20 * 48_000_000, 20000)) + (1 << 32) - 48_000_000 * 5    # through a 32-bit wrap
    delay = rng.gamma(1.5, 0.006, len(ticks)).clip(0, 0.047) + 2e-4
    t_host = 50.0 + ticks / 48e6 + delay
    wrapped = ticks & 0xFFFFFFFF
    whole = RunningClock().map(wrapped, t_host)
    clock, parts = RunningClock(), []
    for a, b in zip([0, 7, 5000, 12001], [7, 5000, 12001, len(ticks)]):
        parts.append(clock.map(wrapped[a:b], t_host[a:b]))
    assert np.array_equal(np.concatenate(parts), whole)
    true = 50.0 + ticks / 48e6 + delay.min()
    late = whole - true
    settled = ticks / 48e6 - ticks[0] / 48e6 > 1.0
    assert late.min() >= -1e-9 and late[settled].max() < 5e-4
    assert np.allclose(device_to_host_time(wrapped, t_host), true, atol=1e-9)     # (the whole stream's least delay)
    # a device clock restart: a new stretch with its own offset
    t2 = np.r_[t_host, t_host[-1] + 0.01 + np.arange(100) * 1e-3]
    tc2 = np.r_[wrapped, 1000 + np.arange(100) * 48_000]
    got = RunningClock().map(tc2, t2)
    assert np.allclose(got[-100:] - t2[-100:], 0.0, atol=1e-6) and np.array_equal(got[:-100], whole)


@pytest.fixture(scope="module")
def haagh(lh, tmp_path_factory):
    """(recording, its stations, a calibration file with the recording's station poses, KN1's wired solve)."""
    from devices.lighthouse.basestation import load_basestations
    from devices.lighthouse.offline import solve_file
    from devices.lighthouse.rec import read_rec
    from devices.lighthouse.replay import stations_for_recording
    rec = read_rec(lh / REC)
    stations, _ = stations_for_recording(rec, load_basestations(lh / (REC + ".json")))
    calib = tmp_path_factory.mktemp("rf2") / "haagh-stations.json"
    calib.write_text(calibration_with_poses((lh / (REC + ".json")).read_text(), {b.channel: b.T_world_lh for b in stations}))
    wired = next(d for d in solve_file(lh / REC, devices=["KN1"]).devices if d.name == "KN1")
    return rec, stations, calib, wired


def test_the_radio_drops_and_delays_what_the_shared_rf_captures_show(haagh, tmp_path):
    from devices.lighthouse.pcap import replay_pcap
    rec, _, _, _ = haagh
    path = tmp_path / "kn1-rf.pcap.gz"
    info = rf_capture_of(rec.devices["KN1"], path, SEEDS[0], HOST_OFFSET)
    st, = replay_pcap(path).devices.values()
    assert st.rf_mode == "raw1" and st.config is not None and st.imu_scale_modes == (3, 2) and st.errors == []
    packets = np.array([p[0] for p in st.rf_packets])
    per_100ms = np.bincount(((packets - packets[0]) / 0.1).astype(int))
    assert per_100ms.max() <= round(0.1 / PACKET_S) + 1
    words = [len(decode_lh2_words(decode_payload(tt, p).light)[0]) for _, tt, p in st.rf_packets]
    assert max(words) <= 6
    # IMU at 250 Hz with runs of lost packets: lh-move misses 4 % of its samples (113 runs in 22.9 s)
    tc = np.array([r[1] for r in st.imu], np.int64)
    gaps = np.round(np.diff(tc) / 192_000).astype(int) - 1
    runs = int(np.sum(gaps > 0))
    dur = (tc[-1] - tc[0]) / 48e6
    assert abs(runs - 113 / 22.9 * dur) < 4 * np.sqrt(113 / 22.9 * dur)
    # every decoded sweep is one of the recording's (no epoch or sensor id gone wrong), most got through
    from watchman_lh2_synth import _ticks, raw_sensor_ids
    d = rec.devices["KN1"]
    W = d.table("W")
    sw = np.array(st.lh2_sweep, float)
    key = lambda ch, sensor, ticks: (np.asarray(ticks, np.int64) << 10) | (np.asarray(sensor, np.int64) << 4) | np.asarray(ch, np.int64)
    sent = key(W["channel"], raw_sensor_ids(d.config, W["sensor"]), _ticks(W))
    assert np.isin(key(sw[:, 1], sw[:, 2], [e[3] for e in st.lh2_sweep]), sent).all()
    assert 0.85 * len(W["t"]) < len(sw) < len(W["t"]) and info["light_words"] == len(W["t"]) + d.count("Y")
    delay = sw[:, 0] - device_to_host_time(np.array([e[3] for e in st.lh2_sweep], np.int64), sw[:, 0])
    assert np.percentile(delay, 99) < 0.05


def test_light_after_an_outage_keeps_its_epoch(haagh, tmp_path):
    """Outages of 0.2-1.0 s (every packet lost, 0.5 a second): the last IMU sample before one is more than half a
    24-bit turn (175 ms) older than the light in the packets sent before the next sample; that light is put in
    the epoch of its own packet's time, so every decoded sweep is still one of the recording's."""
    from devices.lighthouse.pcap import replay_pcap
    from watchman_lh2_synth import _ticks, raw_sensor_ids
    rec = haagh[0]
    d = rec.devices["KN1"]
    path = tmp_path / "kn1-rf-outages.pcap.gz"
    rf_capture_of(d, path, SEEDS[1], HOST_OFFSET, outages_per_s=0.5)
    st, = replay_pcap(path).devices.values()
    tc = np.array([r[1] for r in st.imu], np.int64)
    assert np.sum(np.diff(tc) > 0.2 * 48e6) >= 1        # an outage the light's 24 bits cannot span
    W = d.table("W")
    key = lambda ch, sensor, ticks: (np.asarray(ticks, np.int64) << 10) | (np.asarray(sensor, np.int64) << 4) | np.asarray(ch, np.int64)
    sent = key(W["channel"], raw_sensor_ids(d.config, W["sensor"]), _ticks(W))
    sw = np.array([e[1:4] for e in st.lh2_sweep], np.int64)
    assert len(sw) > 0.4 * len(W["t"]) and np.isin(key(sw[:, 0], sw[:, 1], sw[:, 2]), sent).all()


@pytest.mark.parametrize("seed", SEEDS)
def test_a_moving_controller_over_rf_is_solved_as_its_wired_recording(haagh, tmp_path, seed):
    """KN1 (an Index controller swung at up to 2.8 m/s) over RF: valid poses over >= 80 % of its time and as much
    as wired (less 2 points: 94.1-94.8 % on 40 seeds, wired 94.7 %); its poses within the wired solve's own
    scatter (the wired light solve against itself with the 20 ms cycles shifted in phase: 1.45 / 9.2 mm, 0.70 deg
    median / p95 / median); against the reference as the wired solve is, within the RF poses' own difference from it (KN1's reference misfits its sweeps, by up to 274 mm in
    three episodes: test_lighthouse_reference; which cycles are valid there moves its p95 by a quarter)."""
    from devices.lighthouse.merit import figure_of_merit
    from devices.lighthouse.offline import solve_file
    from devices.lighthouse.replay import compare_to_reference
    rec, stations, calib, wired = haagh
    path = tmp_path / f"kn1-rf-{seed}.pcap.gz"
    info = rf_capture_of(rec.devices["KN1"], path, seed, HOST_OFFSET)
    res = solve_file(f"pcap://{path}", calibration=calib)
    rf, = res.devices
    rf.sol.t = rf.sol.t - HOST_OFFSET
    assert rf.smoothed is not None and not rf.smoothed.refused
    share = figure_of_merit("KN1", rf.sol, res.stations, (info["t_first"], info["t_last"]), rf.stations_seen).valid_share
    wired_share = figure_of_merit("KN1", wired.sol, stations, wired.t_span, wired.stations_seen).valid_share
    assert share >= 0.8 and share >= wired_share - 0.02
    dp, da = agreement(rf.sol, wired.sol)
    assert len(dp) > 0.9 * rf.sol.valid.sum()
    assert np.median(dp) < MEDIAN_MM * 1e-3 and np.percentile(dp, 95) < P95_MM * 1e-3 and np.degrees(np.median(da)) < MEDIAN_DEG
    _, t_ref, T_ref = wired.reference
    c, cw = compare_to_reference(rf.sol, t_ref, T_ref), compare_to_reference(wired.sol, t_ref, T_ref)
    assert c.median_mm < cw.median_mm + 1.5 and c.p95_mm < 1.5 * cw.p95_mm
