"""Lighthouse readers on the real shared captures/recordings: rec, pcap, reports, OOTX, fuzzing."""
from __future__ import annotations

import gzip
import random
import struct
import time
import zlib

import numpy as np
import pytest

from devices.lighthouse import ootx, reports
from devices.lighthouse.basestation import load_basestations, parse_libsurvive_config
from devices.lighthouse.gzio import read_gzip_tolerant
from devices.lighthouse.pcap import replay_bytes, replay_pcap
from devices.lighthouse.rec import parse_rec_text, read_rec
from scanmap.errors import ScanmapError

CAPTURES = ["tracker-gen2-wired-buttons.pcap.gz", "tracker-gen1-wired-buttons.pcap.gz",
            "tracker-gen2-buttons.pcap.gz", "lh2_test_cal.pcap.gz", "tracker-lh-move.pcap.gz"]


@pytest.fixture(scope="module")
def lh2_capture(lh):
    return replay_pcap(lh / "lh2_test_cal.pcap.gz")


# ---------------------------------------------------------------- gzip / rec

def test_gzip_tolerant_keeps_prefix_of_truncated_stream(tmp_path):
    text = "".join(f"{i * 0.001:.6f} T20 Y 2 {i * 937000} {i & 1} 0\n" for i in range(20000)).encode()
    gz = gzip.compress(text)
    probs: list[str] = []
    out = b"".join([read_gzip_tolerant(_write(tmp_path / "a.gz", gz[: len(gz) // 2]), probs)])
    assert 0 < len(out) < len(text) and text.startswith(out)
    assert any("truncated" in p for p in probs)
    probs = []
    assert read_gzip_tolerant(_write(tmp_path / "b.gz", gz + b"junk!"), probs) == text
    assert any("trailing" in p for p in probs)


def _write(p, b):
    p.write_bytes(b)
    return p


def test_rec_haagh_counts_and_reference(lh):
    rec = read_rec(lh / "haagh-tracking.rec.gz")
    assert rec.bad_lines == 0 and not rec.warnings
    t20 = rec.devices["T20"]
    assert t20.count("B") == 19582 and t20.count("W") == 19582 and t20.count("Y") == 1471
    assert t20.count("EXTERNAL_POSE") == 6810          # from the replay_T20 lines
    assert set(rec.lh_poses) == {"previous_LH8", "previous_LH2"}
    assert t20.config["lighthouse_config"]["modelPoints"]
    assert set(np.unique(t20.table("B")["channel"])) == {2.0, 8.0}
    t, T = t20.poses("EXTERNAL_POSE")
    assert T.shape == (6810, 4, 4) and np.allclose(np.linalg.det(T[:, :3, :3]), 1)


def test_rec_truncated_stream_is_read(lh):
    rec = read_rec(lh / "lh2_test_cal.rec.gz")
    assert any("truncated" in w for w in rec.warnings)
    assert 52000 <= rec.lines <= 53500
    assert rec.devices["T20"].count("B") > 20000


def test_rec_truncated_copy_and_garbage(lh, tmp_path):
    raw = (lh / "index-yank-up-down.rec.gz").read_bytes()
    p = _write(tmp_path / "cut.rec.gz", raw[: len(raw) // 3])
    rec = read_rec(p)
    assert rec.lines > 1000 and rec.warnings
    full = read_rec(lh / "index-yank-up-down.rec.gz")
    assert 0 < rec.devices["T20"].count("B") < full.devices["T20"].count("B")
    bad = parse_rec_text("0.1 T20 B 2 3\nnot a line at all\n0.2 T20 B x 1 2 3 4\n0.3 T20 POSE 1 2\n")
    assert bad.bad_lines == 4 and "T20" not in bad.devices
    with pytest.raises(ScanmapError, match="not found"):
        read_rec(tmp_path / "missing.rec.gz")


def test_libsurvive_config_parses(lh):
    cfg = parse_libsurvive_config((lh / "haagh-tracking.rec.gz.json").read_text())
    assert cfg["poser"] == "MPFIT"
    bs = load_basestations(lh / "haagh-tracking.rec.gz.json")
    assert [b.channel for b in bs] == [8, 2]
    assert bs[0].cal[1, 0] == pytest.approx(-0.006183624268)


# ---------------------------------------------------------------- pcap + reports

@pytest.mark.parametrize("name", CAPTURES)
def test_every_report_parses(lh, name):
    cap = replay_pcap(lh / name)
    assert cap.packets > 1000
    for dev in cap.devices.values():
        assert dev.errors == [], dev.errors[:3]
        assert dev.config is not None and dev.config["device_serial_number"].startswith("LHR-")


def test_wired_tracker_rates(lh):
    cap = replay_pcap(lh / "tracker-gen2-wired-buttons.pcap.gz")
    (dev,) = cap.devices.values()
    imu = dev.imu_array()
    # device clock: 48 MHz timecodes 4 ms apart; host clock: samples per second of capture
    dt = np.diff(imu[:, 1])
    assert np.median(dt) / 48e6 == pytest.approx(0.004, rel=0.02)
    host_rate = len(imu) / (imu[-1, 0] - imu[0, 0])
    assert 235 < host_rate < 265
    gen1 = next(iter(replay_pcap(lh / "tracker-gen1-wired-buttons.pcap.gz").devices.values()))
    g = gen1.imu_array()
    assert 235 < len(g) / (g[-1, 0] - g[0, 0]) < 265
    assert len(gen1.light_lh1) > 4000            # 0x21 light reports of the 2017 tracker


def test_lh2_capture_rates(lh2_capture):
    (dev,) = lh2_capture.devices.values()
    imu = dev.imu_array()
    assert 235 < len(imu) / (imu[-1, 0] - imu[0, 0]) < 265
    acc_g = np.linalg.norm(imu[:, 2:5], axis=1) * reports.ACC_LSB_G
    assert np.median(acc_g) == pytest.approx(1.0, abs=0.05)          # at rest: 1 g
    sync = np.asarray(dev.lh2_sync)
    for ch in (6, 10):
        ticks = np.unique(sync[sync[:, 1] == ch, 2])
        d = np.diff(ticks)
        period = np.median(d[d > 400_000])
        assert 48e6 / period == pytest.approx(reports_hz(ch), rel=1e-3)
    sweeps = np.asarray(dev.lh2_sweep)
    assert set(np.unique(sweeps[:, 1]).astype(int)) == {6, 10}
    assert sweeps[:, 2].max() < 32


def reports_hz(ch):
    from devices.lighthouse.lh2 import CHANNEL_HZ
    return CHANNEL_HZ[ch]


def test_ootx_matches_calibration_json(lh, lh2_capture):
    (dev,) = lh2_capture.devices.values()
    frames = dev.ootx_frames()
    bs = {b.channel: b for b in load_basestations(lh / "lh2_test_cal.pcap.gz.json")}
    assert set(frames) == set(bs) == {6, 10}
    for ch, fr in frames.items():
        assert fr.fields["id"] == bs[ch].id
        # half floats carry 11 significant bits; the .json prints 6 decimals
        tol = np.abs(bs[ch].cal) * 2.0 ** -11 + 1e-6
        assert np.all(np.abs(fr.cal - bs[ch].cal) <= tol), (fr.cal, bs[ch].cal)


def test_ootx_decoder_roundtrip_and_bad_crc():
    payload = bytes(range(33))
    bits = _ootx_bits(payload)
    dec = ootx.OotxDecoder()
    got = [f for f in (dec.push(b) for b in bits) if f]
    assert len(got) == 1 and got[0].payload == payload
    bits2 = list(bits)
    bits2[40] ^= 1                      # a data bit of the second word
    dec2 = ootx.OotxDecoder()
    assert not [f for f in (dec2.push(b) for b in bits2) if f]


def _ootx_bits(payload: bytes) -> list[int]:
    body = struct.pack("<H", len(payload)) + payload + (b"\0" if len(payload) % 2 else b"")
    body += struct.pack("<I", zlib.crc32(payload))
    bits = [0] * 17 + [1]
    for i in range(0, len(body), 2):
        word = body[i:i + 2]
        for byte in word:
            bits += [(byte >> (7 - k)) & 1 for k in range(8)]
        bits.append(1)
    return bits + [0] * 5


def test_imu_ring_sequence_handling():
    def report(seqs):
        b = bytes([0x20])
        for s in seqs:
            b += struct.pack("<6hIB", 1, 2, 3, 4, 5, 6, 1000 + s, s & 0xFF)
        return b
    ring = reports.ImuRing()
    assert [s.seq for s in ring.accept(reports.decode_imu(report([10, 11, 12])))] == [10, 11, 12]
    assert [s.seq for s in ring.accept(reports.decode_imu(report([11, 12, 13])))] == [13]
    # far behind (int8 difference negative): a stale ring, dropped
    assert ring.accept(reports.decode_imu(report([200, 201, 202]))) == []
    r2 = reports.ImuRing()
    r2.accept(reports.decode_imu(report([254])))
    assert [s.seq for s in r2.accept(reports.decode_imu(report([255, 0, 1])))] == [255, 0, 1]


def test_lh2_word_decoding():
    sync = (1 << 27) | (1 << 26) | (0x123456 << 2)
    sweep = (17 << 27) | (0x654321 << 3) | 2 | 4
    data = bytes([0x28, 9, (10 << 4) | 1]) + struct.pack("<II", sync, sweep)
    ev, left = reports.decode_light_lh2(data)
    assert left == 0
    assert (ev[0].kind, ev[0].channel, ev[0].time24, ev[0].ootx, ev[0].gen) == ("sync", 10, 0x123456, 1, 1)
    assert (ev[1].kind, ev[1].sensor, ev[1].time24, ev[1].half_clock) == ("sweep", 17, 0x654321, 1)


# ---------------------------------------------------------------- fuzzing

def test_report_decoders_survive_fuzzing(lh2_capture):
    rng = random.Random(1234)
    seeds = [bytes([rid]) + bytes(rng.randrange(256) for _ in range(63))
             for rid in (0x20, 0x21, 0x23, 0x24, 0x25, 0x28, 0x01, 0x11, 0x10)]
    dev = reports.DeviceStream()
    t0 = time.perf_counter()
    for i in range(6000):
        b = bytearray(rng.choice(seeds))
        for _ in range(rng.randrange(1, 6)):
            b[rng.randrange(len(b))] = rng.randrange(256)
        b = bytes(b[: rng.randrange(0, len(b) + 1)])
        dev.handle_interrupt(i * 0.001, 0x81, b)
        if i % 7 == 0:
            dev.handle_feature(b)
    assert time.perf_counter() - t0 < 20


def test_pcap_replay_survives_mutation_and_truncation(lh):
    raw = read_gzip_tolerant(lh / "tracker-gen2-wired-buttons.pcap.gz")[:120_000]
    rng = random.Random(99)
    t0 = time.perf_counter()
    for k in range(25):
        b = bytearray(raw[: rng.randrange(24, len(raw))])
        for _ in range(rng.randrange(1, 40)):
            b[rng.randrange(len(b))] = rng.randrange(256)
        try:
            replay_bytes(bytes(b))
        except ScanmapError:
            pass                       # a clear one-line error is acceptable (e.g. bad magic)
    assert time.perf_counter() - t0 < 30
    with pytest.raises(ScanmapError, match="pcap"):
        replay_bytes(b"\x00" * 30)


def test_rec_parser_survives_fuzzing(lh):
    text = gzip.decompress((lh / "index-yank-up-down.rec.gz").read_bytes()).decode()[:200_000]
    rng = random.Random(5)
    for _ in range(10):
        chars = list(text)
        for _ in range(300):
            chars[rng.randrange(len(chars))] = rng.choice(" \n-.e9xZ\t")
        rec = parse_rec_text("".join(chars))
        assert rec.lines > 0


def test_lh1_pulses_give_libsurvive_angles_and_ootx_ids(lh):
    """Raw LH1 pulses (`C` lines) -> sync classification, OOTX ids, sweep angles == the `A` lines."""
    from devices.lighthouse.lh1 import PulseProcessor
    from devices.lighthouse.model import object_from_config
    rec = read_rec(lh / "lh1_test_cal.rec.gz")
    d = rec.devices["HMD"]
    C, A = d.table("C"), d.table("A")
    obj = object_from_config("HMD", d.config)
    pp = PulseProcessor()
    for s, ts, ln in zip(obj.map_raw_sensors(C["sensor"]), C["timecode"].astype(np.int64), C["length"].astype(int)):
        pp.push(int(s), int(ts), int(ln))
    ids = {b.id for b in load_basestations(lh / "lh1_test_cal.rec.gz.json")}
    assert set(pp.slot_ids().values()) == ids
    ref = {(int(s), int(tc)): (a, int(ac) & 1) for s, tc, a, ac in zip(A["sensor"], A["timecode"], A["angle"], A["acode"])}
    got = [(ang, ax) + ref[(s, tc)] for _, s, ax, ang, tc in pp.out if (s, tc) in ref]
    assert len(got) >= 0.99 * len(ref)
    g = np.array(got)
    assert np.all(np.abs(g[:, 0] - g[:, 2]) < 1e-5) and np.all(g[:, 1] == g[:, 3])
