"""Lighthouse 1 through the Watchman RF dongle (raw mode 0): the compressed light block and a capture solved."""
from __future__ import annotations

import random

import numpy as np
import pytest

from devices.lighthouse.reports import DeviceStream, decode_rf
from devices.lighthouse.watchman import decode_lh1_light, decode_payload

from watchman_lh1_synth import RAW0, light_block, subpacket, thin_syncs, write_rf_capture

# a real report and what libsurvive logged for it (C lines), from the byte-level description of its decoder
EXAMPLE = bytes.fromhex("23801880" "10" "422a3298" "8718930a0db40b9c02b602a7019702" "310a85" "cec8")
HOST_OFFSET = 100.0
EXAMPLE_PULSES = [(19, 2155982675, 3079), (6, 2156200045, 2054), (5, 2156201505, 761), (8, 2156201789, 756)]


def test_the_worked_example_decodes_to_libsurvive_pulses():
    (t16, payload), = decode_rf(EXAMPLE)
    w = decode_payload(t16, payload)
    assert t16 == 0x8080 and w.flags == 0x10 and w.problem == ""
    ref = (0x80 << 24) | 0x850A31
    assert decode_lh1_light(w.light, ref + 2000) == (EXAMPLE_PULSES, "")
    # the 24-bit time goes to the epoch nearest the IMU's unwrapped time, across the 32-bit wrap too
    later = [(s, r + (3 << 32), n) for s, r, n in EXAMPLE_PULSES]
    assert decode_lh1_light(w.light, ref + (3 << 32) - (1 << 22)) == (later, "")


def test_encoded_blocks_round_trip():
    rng = np.random.default_rng(4)
    for _ in range(300):
        m = int(rng.integers(1, 7))
        rise = np.sort(rng.integers(10**6, 10**6 + 60000, m))
        pulses = [(int(rng.integers(0, 32)), int(r), int(rng.integers(1, 4000))) for r in rise]
        blk = light_block(pulses)
        if blk is None:        # too many bytes or edges for one sub-packet
            continue
        got, problem = decode_lh1_light(blk, pulses[0][1])
        assert problem == "" and sorted(got, key=lambda p: (p[1], p[0])) == sorted(pulses, key=lambda p: (p[1], p[0]))


def test_garbage_blocks_never_raise():
    rng = random.Random(8)
    st = DeviceStream(product_id=0x2101, name="WM0")
    st.handle_host_write(0x03FF, RAW0)
    for k in range(3000):
        blk = bytes(rng.randrange(256) for _ in range(rng.randrange(0, 27)))
        pulses, problem = decode_lh1_light(blk, rng.randrange(1 << 34))
        assert problem or all(0 <= s < 32 and 0 <= n < 65536 for s, _, n in pulses)
        flags = rng.choice((0x10, 0x90, 0x80, 0xD0, rng.randrange(256)))
        st.handle_interrupt(k * 1e-3, 0x81, bytes([rng.choice((0x23, 0x24))]) + subpacket(rng.randrange(1 << 32), bytes([flags]) + blk[:25]))
    assert st.errors == [] and len(st.light_lh1) > 0


def test_stream_decodes_raw_mode_0_light_after_an_imu_time():
    st = DeviceStream(product_id=0x2101, name="WM0")
    st.handle_host_write(0x03FF, RAW0)
    (t16, payload), = decode_rf(EXAMPLE)
    for k in range(10):
        st.handle_interrupt(0.001 * k, 0x81, b"\x23" + subpacket(0, b"\xe2\x01"))
    st.handle_interrupt(0.02, 0x81, EXAMPLE)             # no IMU time yet: the epoch is unknown
    assert st.light_lh1 == [] and st.counts[("watchman", "light before any IMU time")] == 1
    imu_tc = (0x80 << 24) | 0x840000
    st.handle_interrupt(0.03, 0x81, b"\x23" + subpacket(imu_tc, b"\x80" + bytes([0x00]) + bytes(12)))
    st.handle_interrupt(0.04, 0x81, EXAMPLE)
    assert [(s, n, r) for _, s, n, r in st.light_lh1] == [(s, n, r) for s, r, n in EXAMPLE_PULSES]


def test_raw_mode_0_light_after_a_long_loss_keeps_its_epoch():
    """The last IMU sample 0.3 s before the light (packets lost in between: more than half a 24-bit turn): the
    block's 24-bit time is put in the epoch of its own packet's time, not a turn early."""
    st = DeviceStream(product_id=0x2101, name="WM0")
    st.handle_host_write(0x03FF, RAW0)
    for k in range(10):
        st.handle_interrupt(0.001 * k, 0x81, b"\x23" + subpacket(0, b"\xe2\x01"))
    imu_tc = (0x80 << 24) | 0x840000
    early = imu_tc - (220 << 16)             # 14.4M ticks: 0.30 s before
    st.handle_interrupt(0.03, 0x81, b"\x23" + subpacket(early, b"\x80" + bytes([0x00]) + bytes(12)))
    st.handle_interrupt(0.34, 0x81, EXAMPLE)
    assert [(s, n, r) for _, s, n, r in st.light_lh1] == [(s, n, r) for s, r, n in EXAMPLE_PULSES]


@pytest.fixture(scope="module")
def lh1_t20(lh):
    from devices.lighthouse.rec import read_rec
    return read_rec(lh / "lh1_test_cal.rec.gz").devices["T20"]


def _unwrap(tc):
    step = np.diff(tc.astype(np.int64))
    return int(tc[0]) + np.r_[0, np.cumsum(np.where(step < -(1 << 31), step + (1 << 32), step))]


def _rf_capture(d, path, seconds: float, ootx: bool = True, stretch: int = 0):
    """The first `seconds` of the recording's wired Tracker (pulses, IMU) as an RF capture; without
    `ootx` every sync's data bit is cleared (no base-station id can be decoded); sync pulses `stretch`
    ticks longer."""
    C, i = d.table("C"), d.table("i")
    t_end = C["t"][0] + seconds
    m, mi = C["t"] < t_end, i["t"] < t_end
    sensor, rise, length = thin_syncs(C["sensor"][m].astype(np.int64), _unwrap(C["timecode"][m]),
                                      C["length"][m].astype(np.int64), late_lit=ootx)
    if not ootx:
        length = np.where((length >= 2750) & ((length - 2750) // 500 & 2 > 0), length - 1000, length)
    length = np.where(length >= 2750, length + stretch, length)
    # host clock = the recording's (its lines lag the device clock by a few ms) + HOST_OFFSET
    t0 = float(np.min(C["t"][m] - _unwrap(C["timecode"][m]) / 48e6))
    # the wired tracker's IMU timecodes run behind its light's and step at the start; over RF both are one
    # clock: each IMU stretch is put on the light's through the host clock
    from devices.lighthouse.imu import device_to_host_time
    tc_imu = np.round((device_to_host_time(i["timecode"][mi], i["t"][mi]) - t0) * 48e6).astype(np.int64)
    imu = np.column_stack([tc_imu] + [i[k][mi] for k in ("ax", "ay", "az", "gx", "gy", "gz")])
    write_rf_capture(path, d.config, (sensor, rise, length), imu, t0 + HOST_OFFSET, seed=3)
    return path, len(sensor), int(m.sum())


@pytest.fixture(scope="module")
def wired_t20(lh):
    """The poses of the wired Tracker from the recording's own angles (`A` lines)."""
    from devices.lighthouse.offline import solve_file
    return next(d for d in solve_file(lh / "lh1_test_cal.rec.gz", devices=["T20"]).devices if d.name == "T20").sol


@pytest.fixture(scope="module")
def lh1_rf(lh1_t20, tmp_path_factory):
    """The wired Tracker (T20) of lh1_test_cal.rec.gz, its first 8 s of pulses and IMU as an RF capture."""
    return _rf_capture(lh1_t20, tmp_path_factory.mktemp("rf") / "t20-lh1-rf.pcap.gz", 8.0)


def test_lh1_rf_capture_is_solved_like_the_wired_recording(lh, lh1_rf, wired_t20):
    from devices.lighthouse.offline import solve_file
    path, n_light, n_wired = lh1_rf
    assert n_light < 0.6 * n_wired                        # the syncs thinned to one sensor per flash
    calib = lh / "lh1_test_cal.rec.gz.json"
    rf = solve_file(path, calibration=calib)
    dev, = rf.devices
    assert "OOTX id" in rf.station_source and "not in the file" not in rf.station_source
    assert dev.stations_seen == [0, 1]
    # the RF IMU samples carry the device clock the light is on: both fusions run
    assert dev.smoothed is not None and not dev.smoothed.refused and dev.accel is not None and not dev.accel.refused
    ok = dev.sol.valid
    t = dev.sol.t[ok] - HOST_OFFSET
    assert ok.sum() / len(ok) > 0.9 and t[-1] - t[0] > 7.0
    w_ok = wired_t20.valid & (wired_t20.t >= t[0]) & (wired_t20.t <= t[-1])
    j = np.clip(np.searchsorted(wired_t20.t[w_ok], t), 0, w_ok.sum() - 1)
    dp = np.linalg.norm(dev.sol.T_world_obj[ok, :3, 3] - wired_t20.T_world_obj[w_ok][j, :3, 3], axis=1)
    # the same light: the wired fit's noise (sub-mm on this still tracker) apart
    assert np.median(dp) < 1e-3 and np.percentile(dp, 95) < 3e-3


def test_lh1_rf_capture_without_calibration_is_skipped_with_a_reason(lh1_rf):
    from devices.lighthouse.offline import solve_file
    res = solve_file(lh1_rf[0])
    assert res.devices == [] and any("LH1 light pulses need the base stations' poses" in w for w in res.warnings)


def test_raw_mode_0_startup_is_dropped_when_the_host_switches_to_lighthouse_2():
    from watchman_lh1_synth import imu_payload
    raw1 = bytes.fromhex("ff8706010100020000")
    st = DeviceStream(product_id=0x2101, name="WM0")
    st.handle_host_write(0x03FF, RAW0)
    for k in range(14):
        st.handle_interrupt(0.004 * k, 0x81, b"\x23" + subpacket(1000 + 192000 * k, imu_payload(1000 + 192000 * k, (0, 0, 4096), (0, 0, 0))))
    assert len(st.imu) == 4
    st.handle_host_write(0x03FF, raw1)
    assert st.imu == [] and st.light_lh1 == [] and st.rf_mode == "raw1"


def test_lh1_without_ootx_ids_puts_the_slots_on_the_stations_that_fit(lh, lh1_t20, tmp_path):
    """In this setup slot 0 (the station flashing first) is the file's lighthouse1: slot k -> station k
    would pair every sweep with the wrong station. The syncs also read 185 ticks longer (the Tracker's
    are ~50 over nominal already): with the code bins fixed at nominal lengths, the flashes over 250
    ticks long read as the next code (the other sweep axis) and the share solved falls to 90 %."""
    from devices.lighthouse.offline import solve_file
    path, _, _ = _rf_capture(lh1_t20, tmp_path / "no-ootx.pcap.gz", 4.0, ootx=False, stretch=185)
    rf = solve_file(path, calibration=lh / "lh1_test_cal.rec.gz.json")
    dev, = rf.devices
    assert "no OOTX id decoded: LH1 sync slots on stations 1/0" in rf.station_source
    assert dev.sol.valid.mean() > 0.9 and np.median(dev.sol.rms_rad[dev.sol.valid]) < 1e-3


def test_lh1_recording_with_raw_pulses_only_is_solved_like_its_angles(lh, tmp_path, wired_t20):
    """A recording with `C` lines and no `A` lines (libsurvive without angle output): its pulses give
    the poses its angles give."""
    import gzip
    from devices.lighthouse.offline import solve_file
    keep = []
    for ln in gzip.open(lh / "lh1_test_cal.rec.gz", "rt", errors="replace"):
        p = ln.split()
        if len(p) >= 3 and p[2] == "A":
            continue
        if len(p) >= 3 and p[2] not in ("CONFIG", "LOG") and p[0][:1].isdigit() and float(p[0]) > 6.0:
            break
        keep.append(ln)
    p = tmp_path / "t20-pulses.rec.gz"
    p.write_bytes(gzip.compress("".join(keep).encode(), compresslevel=1))
    (tmp_path / "t20-pulses.rec.gz.json").write_bytes((lh / "lh1_test_cal.rec.gz.json").read_bytes())
    got = solve_file(p, devices=["T20"]).devices[0].sol
    ref = wired_t20
    assert got.valid.mean() > 0.9
    ok = got.valid & (got.t > got.t[0] + 0.5)
    j = np.clip(np.searchsorted(ref.t, got.t[ok]), 0, len(ref.t) - 1)
    dp = np.linalg.norm(got.T_world_obj[ok, :3, 3] - ref.T_world_obj[j, :3, 3], axis=1)
    assert np.median(dp) < 1e-3


@pytest.mark.parametrize("name", ["tracker-gen2-buttons.pcap.gz", "lh1-rf"])
def test_a_capture_started_after_the_mode_switch_is_read_in_the_layout_its_light_has(lh, lh1_rf, name):
    """No protocol switch in the capture (usbmon started mid-stream): the light blocks decide LH2 (raw mode
    1, the real RF capture) or LH1 (raw mode 0, the simulated one), and everything from the first packet on
    is decoded as the capture with its switch decodes it."""
    from lighthouse_fakes import captured_reports
    from devices.lighthouse.pcap import replay_pcap
    path = lh1_rf[0] if name == "lh1-rf" else lh / name
    _, reports = captured_reports(path)
    ref = next(d for d in replay_pcap(path).devices.values() if d.rf_packets)
    st = DeviceStream(product_id=0x2101, name="WM0")
    skip = len(reports[0x81]) // 3
    for k, r in enumerate(reports[0x81][skip:]):
        st.handle_interrupt(k * 2e-3, 0x81, r)
    assert st.rf_mode == ref.rf_mode
    if st.rf_mode == "raw1":
        assert [e[1:] for e in st.lh2_sweep] == [e[1:] for e in ref.lh2_sweep[-len(st.lh2_sweep):]]
    else:
        assert [e[1:] for e in st.light_lh1] == [e[1:] for e in ref.light_lh1[-len(st.light_lh1):]]
    assert 0.5 * len(ref.imu) < len(st.imu) < len(ref.imu)
