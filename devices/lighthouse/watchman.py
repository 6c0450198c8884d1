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

* Light data (raw mode 0, Lighthouse 1; `decode_lh1_light`): m sensor bytes (sensor id = b >> 3,
  edges = b & 7), then the 2m - 1 time steps between the block's 2m pulse edges as reversed
  7-bit variable-length numbers (read from the back: value = value << 7 | b & 0x7F, the byte with
  bit 7 set is the last and least significant), then the newest edge's 24-bit time (little-endian;
  its epoch is the one nearest the packet's time, `packet_ticks`). Edge times step back from the newest one; pulse i
  (in sensor-byte order) ends at the newest edge no earlier pulse has claimed and starts `edges + 1`
  edges further back. Facts from a byte-level description of libsurvive's `read_light_data`
  (driver_vive.c) checked there on 981,653 RF lightcap elements; its worked example is a test here.

Not decoded: the legacy "v1" event layout that a 2018 Tracker or a Vive wand (subtypes TRACKER /
WAND) uses through the dongle on Lighthouse 1 (libsurvive's `read_event`): no facts or capture of it.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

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


def nearest_ticks(low: int, bits: int, ref: int) -> int:
    """The tick count nearest `ref` (unwrapped ticks) whose low `bits` bits are `low`."""
    turn = 1 << bits
    v = (ref & ~(turn - 1)) | (low & (turn - 1))
    if v - ref > turn >> 1:
        v -= turn
    elif ref - v > turn >> 1:
        v += turn
    return v


def fix_time24(time24: int, ref: int) -> int:
    """The tick count nearest `ref` (unwrapped ticks) whose low 24 bits are `time24`.

    Light can be blocked for longer than a 24-bit turn (0.35 s at 48 MHz); the reference keeps the upper bits
    (`packet_ticks`: the packet's own time, as light is queued at most ~50 ms before its packet is sent).
    """
    return nearest_ticks(time24, 24, ref)


def packet_ticks(time16: int, ref: int) -> int:
    """A packet's send time in unwrapped ticks: its header's bits 16..31 (1.4 ms steps) in the 32-bit turn
    nearest `ref` (the last IMU sample's ticks: a turn is 89 s, no loss run is that long).

    The reference for the packet's light: the last IMU sample can be older than half a 24-bit turn (175 ms)
    after a loss run, and light sent before the next sample would then land a turn (0.35 s) early; the
    packet's own time is within -3.6..+22 ms of its light for 99 % of tracker-lh-move's 47k words.
    """
    return nearest_ticks((time16 & 0xFFFF) << 16, 32, ref)


LH1_MAX_EDGES = 16          # a 26-byte payload holds at most 6 pulses (12 edges)


def _lh1_steps(block: bytes) -> tuple[list[int], list[int]]:
    """Time steps (newest first) read from the back of a light block without its 3 time bytes, and
    before each step the index of the last byte left in front of it (ends[j]: before step j)."""
    steps: list[int] = []
    ends = [len(block) - 1]              # index of the next byte to read, moving towards the front
    end = ends[0]
    # keep reading while more bytes are left than the sensor bytes the edges read so far need
    while end >= 0 and end + 1 > len(steps) // 2 + 1:
        v, k = 0, end
        while k >= 0:
            b = block[k]
            v = (v << 7) | (b & 0x7F)
            k -= 1
            if b & 0x80:
                break
            if k + 1 < len(steps) // 2 + 1:      # ran into the sensor bytes: this step is not one
                return steps, ends
        else:
            return steps, ends
        steps.append(v)
        end = k
        ends.append(k)
        if len(steps) >= LH1_MAX_EDGES:
            break
    return steps, ends


def decode_lh1_light(block: bytes, ref_ticks: int) -> tuple[list[tuple[int, int, int]], str]:
    """Pulses (sensor_raw, rise_ticks, length_ticks), ascending rise time, of one raw-mode-0 light block.

    `ref_ticks`: the device's unwrapped 48 MHz time of the packet (`packet_ticks`; the block's 24-bit time is
    put in the epoch nearest it). Returns ([], problem) when the block does not pair up (libsurvive drops
    such blocks whole); lengths wrap at 16 bits as the format's do.
    """
    if len(block) <= 3:
        return [], "" if not block else "short light block"
    body, t24 = block[:-3], block[-3] | (block[-2] << 8) | (block[-1] << 16)
    steps, ends = _lh1_steps(body)
    if len(steps) % 2 == 0 and steps:
        # an odd number of edges: the last step read was the sensor bytes' tail, give it back
        steps.pop()
    end = ends[len(steps)]
    if not steps:
        return [], "light block without pulses"
    n_pulses = (len(steps) + 1) // 2
    first = end - n_pulses + 1 if end + 1 > n_pulses else 0     # the sensor bytes next to the steps
    sensors = body[first:first + n_pulses]
    if len(sensors) < n_pulses:
        return [], "light block: fewer sensor bytes than pulses"
    edges = fix_time24(t24, ref_ticks) - np.concatenate([[0], np.cumsum(steps)])
    claimed = np.zeros(len(edges), bool)
    out, k = [], -1
    for sb in sensors:
        k += 1
        while k < len(edges) and claimed[k]:
            k += 1
        s = k + (sb & 7) + 1
        if s >= len(edges) or claimed[s]:
            return [], "light block: pulse edges do not pair"
        claimed[s] = True
        out.append((sb >> 3, int(edges[s]), int(edges[k] - edges[s]) & 0xFFFF))
    out.sort(key=lambda p: p[1])
    return out, ""
