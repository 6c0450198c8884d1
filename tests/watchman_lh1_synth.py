"""A simulated Watchman RF dongle on Lighthouse 1 (raw mode 0): real pulses and IMU samples of a wired
recording re-encoded as the dongle's v2 sub-packets and written as a usbmon capture.

The light block layout is the one `devices.lighthouse.watchman.decode_lh1_light` documents; this encoder
is written from that description, not from the decoder. As over RF (a sync flash reaches the host on
about one sensor, at about its full length), each sync flash keeps only its earliest-rising pulse.
"""
from __future__ import annotations

import gzip
import json
import struct
import zlib

import numpy as np

RAW0 = bytes.fromhex("ff8706010000020000")
_USBMON = struct.Struct("<QBBBBHbbqiiII")
MAX_PAYLOAD = 26                 # a sub-packet is 29 bytes: time_hi, size, time_lo, payload


def vlq_reversed(v: int) -> bytes:
    """A time step as the block stores it: least significant 7 bits first, that byte flagged 0x80."""
    out = [0x80 | (v & 0x7F)]
    v >>= 7
    while v:
        out.append(v & 0x7F)
        v >>= 7
    return bytes(out)


def light_block(pulses: list[tuple[int, int, int]]) -> bytes | None:
    """Block of pulses (sensor_raw, rise, length) (ticks, length > 0), or None if it does not fit."""
    edges = sorted([(-(r + n), 0, i) for i, (_, r, n) in enumerate(pulses)] +
                   [(-r, 1, i) for i, (_, r, _n) in enumerate(pulses)])      # newest first, falls first on ties
    pos = {(kind, i): k for k, (_, kind, i) in enumerate(edges)}
    order = sorted(range(len(pulses)), key=lambda i: pos[(0, i)])
    sensors = []
    for i in order:
        between = pos[(1, i)] - pos[(0, i)] - 1
        if between > 7 or pulses[i][0] > 31:
            return None
        sensors.append((pulses[i][0] << 3) | between)
    times = [-e[0] for e in edges]
    steps = b"".join(vlq_reversed(a - b) for a, b in zip(times[-2::-1], times[:0:-1]))
    newest = times[0] & 0xFFFFFF
    block = bytes(sensors) + steps + bytes([newest & 0xFF, (newest >> 8) & 0xFF, newest >> 16])
    return block if 1 + len(block) <= MAX_PAYLOAD else None


def thin_syncs(sensor, rise, length, sync_min=2750, cluster=1500, late_lit=True):
    """Keep the earliest-rising pulse of each sync flash and every shorter pulse (without `late_lit`, not
    those of sensors lit late by a flash: shorter than a sync, ending with it). Arrays in, arrays out."""
    o = np.argsort(rise, kind="stable")
    sensor, rise, length = sensor[o], rise[o], length[o]
    s = length >= sync_min
    keep = ~s
    idx = np.flatnonzero(s)
    first = np.r_[True, np.diff(rise[idx]) > cluster]
    keep[idx[first]] = True
    if not late_lit:
        ends = np.sort(rise[idx] + length[idx])
        end = rise + length
        j = np.clip(np.searchsorted(ends, end), 1, len(ends) - 1)
        near = np.minimum(np.abs(end - ends[j - 1]), np.abs(end - ends[j])) < 300
        keep &= s | ~near
    return sensor[keep], rise[keep], length[keep]


def pack_pulses(sensor, rise, length, max_pulses=6):
    """Greedy groups of pulses in falling-edge order, each as one light block: [(newest tick, block)]."""
    o = np.argsort(rise + length, kind="stable")
    pulses = [(int(sensor[i]), int(rise[i]), int(length[i])) for i in o if length[i] > 0]
    out, group = [], []
    for p in pulses:
        trial = group + [p]
        if len(trial) <= max_pulses and light_block(trial) is not None:
            group = trial
            continue
        if group:
            out.append((max(r + n for _, r, n in group), light_block(group)))
        group = [p]
    if group:
        out.append((max(r + n for _, r, n in group), light_block(group)))
    return out


def subpacket(time32: int, payload: bytes) -> bytes:
    t16 = (time32 >> 16) & 0xFFFF
    body = bytes([t16 >> 8, len(payload) + 1, t16 & 0xFF]) + payload
    return body + bytes(29 - len(body))


def imu_payload(tc: int, acc, gyro) -> bytes:
    return b"\x80" + struct.pack("<B6h", (tc >> 8) & 0xFF, *[int(v) for v in acc], *[int(v) for v in gyro])


class PcapWriter:
    """usbmon (link type 220) records: interrupt-IN completions and control transfers of one device."""

    def __init__(self, bus=1, dev=2):
        self.bus, self.dev, self.urb = bus, dev, 0
        self.out = [struct.pack("<IHHiIII", 0xA1B2C3D4, 2, 4, 0, 0, 256, 220)]

    def _rec(self, t, kind, xfer, ep, setup: bytes | None, data: bytes):
        sec, usec = int(t), int(round((t - int(t)) * 1e6))
        hdr = _USBMON.pack(self.urb, ord(kind), xfer, ep, self.dev, self.bus, 0 if setup else ord("-"), 0,
                           sec, usec, 0, len(data), len(data)) + (setup or bytes(8)) + bytes(16)
        self.out.append(struct.pack("<IIII", sec, usec, 64 + len(data), 64 + len(data)) + hdr + data)

    def interrupt(self, t, data: bytes):
        self.urb += 1
        self._rec(t, "C", 1, 0x81, None, data)

    def get_feature(self, t, report_id: int, data: bytes):
        self.urb += 1
        self._rec(t, "S", 2, 0x80, struct.pack("<BBHHH", 0xA1, 0x01, 0x0300 | report_id, 0, 64), b"")
        self._rec(t + 1e-4, "C", 2, 0x80, None, data)

    def set_feature(self, t, data: bytes):
        self.urb += 1
        self._rec(t, "S", 2, 0x00, struct.pack("<BBHHH", 0x21, 0x09, 0x0300 | data[0], 0, len(data)), data)

    def bytes(self) -> bytes:
        return b"".join(self.out)


def handshake(w: PcapWriter, config: dict, t: float, mode: bytes, imu_scales: tuple[int, int] | None = None) -> None:
    """What the host reads and writes before the data, from host time `t`: the device config (features 0x10,
    0x11), the IMU range modes (0x01, if given), the protocol switch `mode`, and the 10 packets after it that
    a host drops."""
    blob = zlib.compress(json.dumps(config).encode())
    w.get_feature(t, 0x10, bytes([0x10, len(blob) >> 8, len(blob) & 0xFF]))
    for k in range(0, len(blob) + 1, 62):
        chunk = blob[k:k + 62]
        w.get_feature(t + 1e-3 * (k // 62 + 1), 0x11, bytes([0x11, len(chunk)]) + chunk)
    if imu_scales is not None:
        w.get_feature(t + 0.4, 0x01, bytes([0x01, *imu_scales]))
    w.set_feature(t + 0.5, mode)
    for k in range(10):
        w.interrupt(t + 0.6 + 1e-3 * k, b"\x23" + subpacket(0, b"\xe2\x01"))


def write_rf_capture(path, config: dict, light, imu, t0_host: float, seed: int = 0) -> None:
    """Capture of a Watchman dongle in raw mode 0. `light` (sensor_raw, rise, length) int arrays (ticks,
    unwrapped), `imu` (n,7): timecode ticks (unwrapped), acc x3, gyro x3 counts. Host time =
    t0_host + ticks / 48 MHz + a USB delay of 0.2-2 ms."""
    rng = np.random.default_rng(seed)
    w = PcapWriter()
    t = t0_host + min(int(light[1][0]), int(imu[0, 0])) / 48e6 - 1.0     # the handshake, 1 s before the data
    assert t >= 0, "host times before the epoch"
    handshake(w, config, t, RAW0)
    sub = [(int(r[0]), imu_payload(int(r[0]), r[1:4], r[4:7])) for r in imu]
    sub += [(tick + 4800, b"\x10" + blk) for tick, blk in pack_pulses(*light)]     # sent 0.1 ms after
    sub.sort(key=lambda s: s[0])
    k = 0
    while k < len(sub):
        pair = k + 1 < len(sub) and rng.random() < 0.5 and sub[k + 1][0] - sub[k][0] < 48000
        tick = sub[k + 1][0] if pair else sub[k][0]
        data = b"\x24" if pair else b"\x23"
        for tk, p in sub[k:k + (2 if pair else 1)]:
            data += subpacket(tk, p)
        w.interrupt(t0_host + tick / 48e6 + rng.uniform(2e-4, 2e-3), data)
        k += 2 if pair else 1
    path.write_bytes(gzip.compress(w.bytes(), compresslevel=1))
    path.with_name(path.name + ".usbdevs").write_text("10462 8449 1 2 WM0\n")
