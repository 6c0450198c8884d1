"""Payloads of the Watchman RF dongle (28de:2101 / 2102) packets: the "v2" layout with a flags byte.

Format facts (from libsurvive's `src/driver_vive.c` descriptions, checked on the shared captures
`tracker-gen2-buttons.pcap.gz` and `tracker-lh-move.pcap.gz`, where 99 % of the packets are consumed
to their last byte by this layout):

* A report 0x23 holds one packet, 0x24 two (the second 29 bytes after the first). A packet is
  ``[time_hi, size, time_lo]`` then ``size - 1`` payload bytes; ``time16 = time_hi << 8 | time_lo``
  holds bits 16..31 of the device's 48 MHz clock.
* The payload starts with a flags byte: 0x80 IMU sample, 0x40 metadata, 0x20 input, 0x10 light data
  (the other bits unknown), in that order in the bytes that follow. Flags 0xE2 is a heartbeat.
* IMU (13 bytes): one time byte (bits 8..15 of the clock: timecode = time16 << 16 | byte << 8), then
  int16 little-endian accelerometer x, y, z and gyro x, y, z (the wired tracker's counts and scale).
* Metadata: a marker byte, then 1 byte for marker 0x80 (battery: bit 7 charging, bits 0..6 percent),
  1 byte for 0x20, 2 bytes for 0x30; with another marker the rest of the packet is of unknown layout.
* Input: an input-flags byte; if any of its bits 0..2 is set: a buttons byte (bit 0), a trigger byte
  (bit 2), a 4-byte touchpad pair (bit 1), in that order; otherwise a type byte, 0xA1 followed by
  7 bytes (Index controller touch/proximity/force); another type leaves the rest unknown.
* Light data (raw mode 1, Lighthouse 2): the rest of the payload is the byte stream of the wired
  report 0x28 (channel bytes with bit 0 set; channel = byte >> 4; bits 1 and 3 set = unknown, stop;
  bit 2 = two stations on one channel), uint32 sync/sweep words with 24-bit times (see
  `reports.decode_lh2_words`).

Not decoded: the "v1" layout that LH1 trackers and wands use through the dongle (compressed
light-pulse deltas): there is no capture of it here to check a decoder against.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass

FLAG_IMU = 0x80
FLAG_META = 0x40
FLAG_INPUT = 0x20
FLAG_LIGHT = 0x10
HEARTBEAT = 0xE2
_IMU = struct.Struct("<B6h")        # 13 bytes
_META_LEN = {0x80: 1, 0x20: 1, 0x30: 2}


@dataclass
class WatchmanPayload:
    flags: int = 0
    imu: tuple | None = None          # (timecode32, ax, ay, az, gx, gy, gz)
    battery: int | None = None        # raw battery byte
    buttons: int | None = None
    light: bytes = b""                # raw-mode-1 byte stream (decode with reports.decode_lh2_words)
    heartbeat: bool = False
    problem: str = ""                 # why decoding stopped early ("" when the layout was followed)
    consumed: int = 0                 # payload bytes accounted for


def decode_payload(time16: int, p: bytes) -> WatchmanPayload:
    """One v2 payload. Never raises: a short or unknown part ends decoding with `problem` set."""
    out = WatchmanPayload()
    if not p:
        out.problem = "empty payload"
        return out
    out.flags = f = p[0]
    i = 1
    if f == HEARTBEAT:
        out.heartbeat, out.consumed = True, len(p)
        return out
    if f & FLAG_IMU:
        if i + _IMU.size > len(p):
            out.problem, out.consumed = "short IMU sample", i
            return out
        lsb, ax, ay, az, gx, gy, gz = _IMU.unpack_from(p, i)
        out.imu = (((time16 & 0xFFFF) << 16) | (lsb << 8), ax, ay, az, gx, gy, gz)
        i += _IMU.size
    if f & FLAG_META:
        if i >= len(p):
            out.problem, out.consumed = "short metadata", i
            return out
        marker = p[i]
        n = _META_LEN.get(marker)
        if n is None:
            out.problem, out.consumed = f"unknown metadata marker 0x{marker:02x}", i
            return out
        if i + 1 + n > len(p):
            out.problem, out.consumed = "short metadata", i
            return out
        if marker == 0x80:
            out.battery = p[i + 1]
        i += 1 + n
    if f & FLAG_INPUT:
        if i >= len(p):
            out.problem, out.consumed = "short input", i
            return out
        inflags = p[i]
        i += 1
        if inflags & 0x07:
            n = (inflags & 1) + ((inflags >> 2) & 1) + 4 * ((inflags >> 1) & 1)
            if i + n > len(p):
                out.problem, out.consumed = "short input", i
                return out
            if inflags & 1:
                out.buttons = p[i]
            i += n
        else:
            if i >= len(p) or p[i] != 0xA1:
                out.problem, out.consumed = "unknown input type", i
                return out
            if i + 8 > len(p):
                out.problem, out.consumed = "short input", i
                return out
            i += 8
    if f & FLAG_LIGHT:
        out.light = bytes(p[i:])
        i = len(p)
    out.consumed = i
    if i < len(p) and not out.problem:
        out.problem = "bytes after the flagged parts"
    return out


def fix_time24(time24: int, ref: int) -> int:
    """The tick count nearest `ref` (unwrapped IMU ticks) whose low 24 bits are `time24`.

    Light can be blocked for longer than a 24-bit turn (0.35 s at 48 MHz); the IMU clock, sampled
    every few ms in the same packets, keeps the upper bits.
    """
    v = (ref & ~0xFFFFFF) | (time24 & 0xFFFFFF)
    if v - ref > (1 << 23):
        v -= 1 << 24
    elif ref - v > (1 << 23):
        v += 1 << 24
    return v
