"""The vectorised `.rec` reader against the line-by-line one, and incremental reading of recordings and captures.

`read_rec` splits and converts blocks of lines with numpy (`devices.lighthouse.recscan`); the result must be
that of the line-by-line reader (`read_rec(..., vectorised=False)`), field by field, on every shared recording
and on damaged text. Both readers and the pcap replay read files piece by piece: memory stays bounded
whatever the file's size.
"""
from __future__ import annotations

import gzip
import random
import struct

import numpy as np
import pytest

from bad_input import bounded_memory
from devices.lighthouse.rec import read_rec

RECORDINGS = ["haagh-tracking.rec.gz", "index-yank-up-down.rec.gz", "lh1_test_cal.rec.gz", "lh2_test_cal.rec.gz"]


def assert_same_recording(a, b) -> None:
    """Every field of two Recordings equal (arrays bit for bit, NaN equal to NaN; dict orders too)."""
    assert (a.lines, a.bad_lines, a.warnings) == (b.lines, b.bad_lines, b.warnings)
    assert a.op_counts == b.op_counts and a.options == b.options
    assert list(a.lh_poses) == list(b.lh_poses)
    for k in a.lh_poses:
        assert np.array_equal(a.lh_poses[k], b.lh_poses[k])
    assert list(a.devices) == list(b.devices)
    for name, da in a.devices.items():
        db = b.devices[name]
        assert da.config == db.config
        assert list(da.events) == list(db.events), name
        for op, cols in da.events.items():
            assert list(cols) == list(db.events[op])
            for c, v in cols.items():
                w = db.events[op][c]
                assert v.shape == w.shape and np.array_equal(v, w, equal_nan=True), (name, op, c)
                assert np.array_equal(np.signbit(v), np.signbit(w)), (name, op, c)


@pytest.mark.parametrize("name", RECORDINGS)
def test_vectorised_reader_equals_line_reader_on_shared_recordings(lh, name):
    fast = read_rec(lh / name)
    assert_same_recording(fast, read_rec(lh / name, vectorised=False))
    assert fast.devices and fast.lines > 40_000


_JUNK = [" ", "\t", "\x0b", "\x1c", "é", "\x00", "e", "E+", "-", ".", "nan", "inf", "x", "_", "0", "9", "\r",
         "1e-3", "+", "00000000000000001", "LONG_DEVICE_NAME_OVER_24_BYTES"]


def _damaged_text(lh, seed: int) -> str:
    """Lines of the shared recordings (CONFIG, station poses and options included) with fields damaged."""
    rng = random.Random(seed)
    text = []
    for name in ("lh1_test_cal.rec.gz", "haagh-tracking.rec.gz", "lh2_test_cal.rec.gz"):
        with gzip.open(lh / name, "rt", errors="replace") as f:
            lines = [next(f) for _ in range(3000)]
        text += [l for l in lines if " CONFIG " in l or " OPTION " in l or "LH" in l.split()[1]] + lines[::7]
    rng.shuffle(text)
    out = []
    for line in text:
        r = rng.random()
        if r < 0.3 and " CONFIG " not in line:
            parts = line.split(" ")
            i = rng.randrange(len(parts))
            parts[i] = rng.choice([parts[i][:rng.randrange(len(parts[i]) + 1)] + rng.choice(_JUNK),
                                   rng.choice(_JUNK), "", "-0", ".5", "5.", "+.25", "1.2.3", "1_0", "12345678901234567"])
            line = " ".join(parts)
        elif r < 0.35:
            line = line.replace(" ", rng.choice(["  ", "\t", " \x0c"]))
        elif r < 0.4:
            line = line.rstrip("\n") + "\r\n"
        elif r < 0.42:
            line = "\n"
        out.append(line)
    return "".join(out)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_vectorised_reader_equals_line_reader_on_damaged_text(lh, tmp_path, seed):
    text = _damaged_text(lh, seed)
    plain = tmp_path / "damaged.rec"
    plain.write_bytes(text.encode("utf-8"))
    cut = tmp_path / "damaged.rec.gz"
    gz = gzip.compress(text.encode("utf-8"))
    cut.write_bytes(gz[: int(len(gz) * 0.8)])             # a truncated stream too
    for p in (plain, cut):
        fast = read_rec(p)
        assert_same_recording(fast, read_rec(p, vectorised=False))
        assert fast.bad_lines > 10 and fast.devices


def test_reused_work_buffers_leave_no_trace_between_blocks(lh):
    """scan_block keeps its per-byte arrays from block to block (fresh ones were page-faulted in each time):
    a short block after a long one, and a damaged one between clean ones, read as each does alone."""
    from devices.lighthouse.gzio import iter_line_blocks
    from devices.lighthouse.rec import RecBuilder
    from devices.lighthouse.recscan import scan_block
    blocks = list(iter_line_blocks(lh / "lh2_test_cal.rec.gz", []))[:3]
    junk = random.Random(3)
    bad = "".join(c if junk.random() > 0.02 else junk.choice(_JUNK) for c in blocks[1].decode()).encode()
    order = [blocks[0], blocks[1][:5000].rsplit(b"\n", 1)[0] + b"\n", bad, blocks[2], b"1.5 KN0 i 1 2\n"]
    shared = RecBuilder()
    for k, block in enumerate(order):
        alone = RecBuilder()
        scan_block(block, alone, 4096)
        before = {key: len(v) for key, v in shared.blocks.items()}, shared.bad, shared.lines
        scan_block(block, shared, 4096)
        assert shared.bad - before[1] == alone.bad, k
        for key, parts in alone.blocks.items():
            lineno, rows = shared.blocks[key][before[0].get(key, 0)]
            assert np.array_equal(lineno - before[2], parts[0][0]) and rows.tobytes() == parts[0][1].tobytes(), (k, key)


def test_plain_rec_is_read_incrementally(tmp_path):
    """A 36 MB uncompressed recording: peak memory well below the file (it was read whole), whatever its size."""
    p = tmp_path / "long.rec"
    body = "".join(f"{i * 1e-3:.6f} T20 VELOCITY 0.1 0.2 0.3 0.01 0.02 0.03\n" for i in range(20_000))
    step = len(body.encode())
    with open(p, "w") as f:
        f.write("0.000001 T20 B 2 3 123456 0 0.25\n" * 50)
        for _ in range((36 << 20) // step):
            f.write(body)
    assert p.stat().st_size > 34 << 20
    with bounded_memory(32e6):            # (about 50 bytes per byte of a 512 KB block, whatever the file)
        rec = read_rec(p)
    assert rec.devices["T20"].count("B") == 50 and rec.bad_lines == 0
    assert rec.op_counts[("T20", "VELOCITY")] == 20_000 * ((36 << 20) // step)


def _usbmon_record(t: float, xfer: int, data: bytes) -> bytes:
    hdr = struct.pack("<QBBBBHbbqiiII", 1, ord("C"), xfer, 0x81, 5, 1, 1, 0, int(t), 0, 0, len(data), len(data))
    hdr += b"\0" * (64 - len(hdr))
    pkt = hdr + data
    return struct.pack("<IIII", int(t), int((t % 1) * 1e6), len(pkt), len(pkt)) + pkt


def test_pcap_is_read_incrementally(tmp_path):
    """A 6 MB uncompressed capture (bulk transfers the replay ignores) and a zero-filled tail: bounded memory,
    every packet seen, one warning line for all the empty records."""
    from devices.lighthouse.pcap import replay_pcap

    p = tmp_path / "big.pcap"
    head = struct.pack("<IHHiIII", 0xA1B2C3D4, 2, 4, 0, 0, 65535, 220)
    recs = b"".join(_usbmon_record(1000 + i * 1e-3, 3, bytes(range(200))) for i in range(1000))
    n = (6 << 20) // len(recs)
    with open(p, "wb") as f:
        f.write(head)
        for _ in range(n):
            f.write(recs)
        f.write(b"\0" * (1 << 18))                        # 16384 records of 0 bytes
    with bounded_memory(3e6):             # (tracemalloc slows the replay 20x: a small file)
        cap = replay_pcap(p)
    assert cap.packets == 1000 * n
    assert len(cap.warnings) == 1 and "16384 short usbmon record(s) skipped" in cap.warnings[0], cap.warnings
