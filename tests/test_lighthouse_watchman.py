"""RF dongle (Watchman, 28de:2101) payloads: v2 layout, mode switch, and the real captures."""
from __future__ import annotations

import random
import struct

import numpy as np
import pytest

from devices.lighthouse.reports import DeviceStream, decode_lh2_words, decode_rf
from devices.lighthouse.watchman import decode_payload, fix_time24

RAW1 = bytes.fromhex("ff8706010100020000")       # the protocol switch the host sends (raw mode 1)
RAW0 = bytes.fromhex("ff8706010000020000")


def imu_part(lsb=0x11, acc=(7, -114, -4116), gyro=(-15, 6, -4)):
    return struct.pack("<B6h", lsb, *acc, *gyro)


def sweep_word(sensor, t24, half=0):
    return struct.pack("<I", (sensor << 27) | ((t24 & 0xFFFFFF) << 3) | (half << 2) | 2)


def sync_word(t24, ootx=0, gen=0):
    return struct.pack("<I", (gen << 27) | (ootx << 26) | ((t24 & 0xFFFFFF) << 2))


def test_payload_layouts():
    w = decode_payload(0xB5F3, b"\x80" + imu_part())
    assert w.imu == ((0xB5F3 << 16) | (0x11 << 8), 7, -114, -4116, -15, 6, -4) and w.problem == ""
    # IMU + metadata (battery) + input (buttons, trigger) + light, in that order
    light = b"\x31" + sync_word(1000) + sweep_word(5, 2000)
    p = b"\xF0" + imu_part() + b"\x80\xE3" + b"\x05\x01\x7F" + light
    w = decode_payload(1, p)
    assert (w.battery, w.buttons, w.light, w.problem, w.consumed) == (0xE3, 1, light, "", len(p))
    ev, left = decode_lh2_words(w.light, strict_channel=True)
    assert left == 0 and [(e.kind, e.channel, e.time24, e.sensor) for e in ev] == \
        [("sync", 3, 1000, -1), ("sweep", 3, 2000, 5)]
    # Index controller input (type 0xA1 + 7 bytes), then light
    w = decode_payload(1, b"\x30\x00\xA1" + bytes(7) + light)
    assert w.light == light and w.problem == ""
    assert decode_payload(1, b"\xE2\x01\x02").heartbeat
    assert "unknown metadata marker 0x70" == decode_payload(1, b"\x40\x70\x00").problem
    assert "unknown input type" == decode_payload(1, b"\x20\x00\x42").problem
    assert "short IMU sample" == decode_payload(1, b"\x80" + imu_part()[:5]).problem


def test_rf_framing_payload_is_size_minus_one():
    pkt = bytes([0xB5, 15, 0xF3]) + b"\x80" + imu_part() + b"\x17"     # 0x17: the byte after the payload
    (t16, payload), = decode_rf(b"\x23" + pkt + bytes(30 - 1 - len(pkt)))
    assert t16 == 0xB5F3 and payload == b"\x80" + imu_part()


def test_fix_time24_nearest_to_reference():
    ref = 5 * (1 << 24) + 100
    assert fix_time24(200, ref) == 5 * (1 << 24) + 200
    assert fix_time24(0xFFFFF0, ref) == 5 * (1 << 24) - 16            # just before the reference's turn
    assert fix_time24(50, 6 * (1 << 24) - 10) == 6 * (1 << 24) + 50     # just after


def test_stream_decodes_only_after_the_raw1_switch():
    st = DeviceStream(product_id=0x2101, name="WM0")

    def report(t16, payload):
        body = bytes([t16 >> 8, len(payload) + 1, t16 & 0xFF]) + payload + b"\x00"
        return b"\x23" + body + bytes(max(0, 29 - len(body)))

    st.handle_host_write(0x03FF, RAW0)
    st.handle_interrupt(0.0, 0x81, report(0x100, b"\x80" + imu_part()))
    assert st.rf_mode == "raw0" and st.imu == []
    st.handle_host_write(0x03FF, RAW1)
    for k in range(12):         # 10 skipped after the switch, then decoded
        st.handle_interrupt(0.01 * k, 0x81, report(0x100 + 3 * k, b"\x80" + imu_part(lsb=k)))
    assert st.rf_mode == "raw1" and len(st.imu) == 2
    tc = st.imu[-1][1]
    # the light's packet sent 1.4 ms after its words (its time16: bits 16..31 of the clock)
    st.handle_interrupt(0.2, 0x81, report((tc >> 16) + 1, b"\x10\x71" + sync_word((tc & 0xFFFFFF) + 480)
                                          + sweep_word(9, (tc & 0xFFFFFF) + 9000)))
    assert [r[1:3] for r in st.lh2_sync] == [(7, (tc & ~0xFFFFFF) + (tc & 0xFFFFFF) + 480)]
    assert st.lh2_sweep[0][1:4] == (7, 9, tc + 9000)
    assert st.errors == []


def test_fuzzed_payloads_never_raise():
    rng = random.Random(6)
    st = DeviceStream(product_id=0x2101)
    st.handle_host_write(0x03FF, RAW1)
    base = b"\xF0" + imu_part() + b"\x80\xE3\x05\x01\x7F\x31" + sync_word(1000) + sweep_word(5, 2000)
    for n in range(3000):
        if n % 3 == 0:
            p = bytes(rng.randrange(256) for _ in range(rng.randrange(0, 27)))
        else:
            b = bytearray(base[:rng.randrange(len(base) + 1)])
            for _ in range(rng.randrange(3)):
                if b:
                    b[rng.randrange(len(b))] = rng.randrange(256)
            p = bytes(b)
        decode_payload(rng.randrange(65536), p)
        st.handle_interrupt(n * 1e-3, 0x81, bytes([rng.choice((0x23, 0x24))]) + p[:58])


@pytest.fixture(scope="module")
def rf(shared_data):
    from devices.lighthouse.pcap import replay_pcap
    d = shared_data / "lighthouse"
    out = {}
    for name in ("tracker-gen2-buttons", "tracker-lh-move"):
        p = d / f"{name}.pcap.gz"
        if not p.exists():
            pytest.skip("no RF captures")
        cap = replay_pcap(p)
        (st,) = cap.devices.values()
        out[name] = (cap, st)
    return out


@pytest.mark.parametrize("name,lo,hi", [("tracker-gen2-buttons", 249, 252), ("tracker-lh-move", 240, 252)])
def test_captured_imu_rate(rf, name, lo, hi):
    cap, st = rf[name]
    assert st.product_id == 0x2101 and st.rf_mode == "raw1"
    imu = st.imu_array()
    tc = np.unwrap(imu[:, 1], period=2.0 ** 32)
    assert np.all(np.diff(tc) > 0)
    # one sample every 191744 ticks of 48 MHz (3.995 ms); the RF link loses a few in tracker-lh-move
    assert np.median(np.diff(tc)) == 191744
    dev_rate = (len(tc) - 1) / ((tc[-1] - tc[0]) / 48e6)
    host_rate = len(imu) / (imu[-1, 0] - imu[0, 0])
    assert lo < dev_rate < hi and lo - 2 < host_rate < hi + 2
    g = np.linalg.norm(imu[:, 2:5], axis=1) * (2.0 / 8192.0)           # wired tracker's scale, in g
    assert 0.95 < np.median(g) < 1.05


@pytest.mark.parametrize("name,channels,min_sweeps", [("tracker-gen2-buttons", [15], 1500),
                                                      ("tracker-lh-move", [0, 3, 7, 11], 40000)])
def test_captured_light(rf, name, channels, min_sweeps):
    cap, st = rf[name]
    n_sensors = len(st.config["lighthouse_config"]["modelPoints"])
    sw = np.asarray(st.lh2_sweep, float)
    sy = np.asarray(st.lh2_sync, float)
    assert len(sw) > min_sweeps and sorted(set(sy[:, 1].astype(int))) == channels
    assert sw[:, 2].min() >= 0 and sw[:, 2].max() < n_sensors == 22
    for ch in channels:          # times per channel, expanded from 24 bits with the IMU clock
        y = sy[sy[:, 1] == ch, 2]
        assert np.all(np.diff(y) >= 0)
        # sweeps of one rotor turn may come a few ticks out of order; never a 24-bit turn off
        d = np.diff(sw[sw[:, 1] == ch, 3])
        assert d.min() > -1000 and np.mean(d >= 0) > 0.95
    light_span = (sw[-1, 3] - sw[0, 3]) / 48e6
    assert light_span < cap.duration and light_span / (sw[-1, 0] - sw[0, 0]) == pytest.approx(1, abs=0.01)
    assert st.errors == [] and st.counts.get(("watchman", "word before any channel byte"), 0) < 20


def test_rf_capture_through_the_pcap_source(shared_data):
    from devices.trackers.registry import open_pose_source
    p = shared_data / "lighthouse" / "tracker-lh-move.pcap.gz"
    src = open_pose_source(f"pcap://{p}?pace=0").open()
    S = []
    for s in src.samples():
        S.append(s)
        if len(S) == 15:
            break
    assert {s.device_id for s in S} == {"LHR-BAB3D7B1"} and np.all(np.diff([s.t_device for s in S]) > 0)
    assert src.stream.rf_mode == "raw1"


def test_rf_capture_solves_once_the_station_is_in_place(rf, shared_data):
    """With the capture's calibration (the final station poses) the poses are valid from ~10 s on.

    In the first ~10 s every window has a ~58 mrad residual: the .json holds the station poses of
    after the move. Solving the whole capture takes minutes on this machine (failed windows are slow),
    so the test solves the part after 12 s.
    """
    import copy

    from devices.lighthouse.basestation import load_basestations
    from devices.lighthouse.replay import solve_stream
    cap, st = rf["tracker-lh-move"]
    stations = load_basestations(shared_data / "lighthouse" / "tracker-lh-move.pcap.gz.json")
    assert sorted(b.channel for b in stations) == [0, 3, 7, 11]
    part = copy.copy(st)
    t0 = cap.t_first + 12.0
    part.lh2_sweep = [r for r in st.lh2_sweep if r[0] > t0]
    part.lh2_sync = [r for r in st.lh2_sync if r[0] > t0 - 0.05]
    _, sol = solve_stream(part, stations)
    assert len(sol) > 400 and sol.valid.mean() > 0.95
    assert np.nanmedian(sol.rms_rad[sol.valid]) < 1.5e-3 and np.median(sol.sensors[sol.valid]) >= 8


def test_live_dongle_is_switched_to_raw1(shared_data):
    from devices.lighthouse import usb as lusb
    from lighthouse_fakes import Clock, FakeDevice, FakeUtil, captured_reports, core
    p = shared_data / "lighthouse" / "tracker-lh-move.pcap.gz"
    features, reports = captured_reports(p)
    dev = FakeDevice(0x2101, features, reports)
    t = lusb.UsbTracker(dev, core=core, util=FakeUtil(), clock=Clock()).open()
    assert dev.writes == [(0x21, 0x09, 0x03FF, RAW1)] and t.stream.rf_mode == "raw1"
    t.poll(duration_s=2.0)
    assert len(t.stream.imu) > 100 and len(t.stream.lh2_sweep) > 1000 and t.stream.errors == []
    t.close()


def test_info_on_an_rf_capture(shared_data, capsys):
    import json

    from scanmap.cli import main
    p = shared_data / "lighthouse" / "tracker-lh-move.pcap.gz"
    assert main(["lighthouse", "info", f"pcap://{p}?pace=0", "--json"]) == 0
    (s,) = json.loads(capsys.readouterr().out)["streams"]
    assert s["product_id"] == "0x2101" and s["lh2_channels"] == [0, 3, 7, 11] and 240 < s["imu_hz"] < 252
    assert s["rf"]["mode"] == "raw1" and s["rf"]["battery"] == 99 and s["errors"] == []


def test_rf_imu_matches_the_same_tracker_wired(rf, shared_data):
    """LHR-BAB3D7B1 is in the wired capture too: same gravity axis and scale, same gyro bias (counts)."""
    from devices.lighthouse.pcap import replay_pcap
    (wired,) = replay_pcap(shared_data / "lighthouse" / "tracker-gen2-wired-buttons.pcap.gz").devices.values()
    w = wired.imu_array()
    for name in rf:
        st = rf[name][1]
        assert st.config["device_serial_number"] == wired.config["device_serial_number"]
        a = st.imu_array()
        assert np.median(a[:, 4]) == pytest.approx(np.median(w[:, 4]), abs=30)         # z: -1 g
        assert np.all(np.abs(np.median(a[:, 5:8], 0) - np.median(w[:, 5:8], 0)) < 10)  # gyro bias
