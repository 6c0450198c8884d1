"""Decoding of the Valve devices' HID reports, and the one handler that live USB and capture replay share.

Pure functions decode one report's bytes (never raise on short or garbage input: they decode what
is complete and count the rest); `DeviceStream` keeps the per-device state (IMU ring sequence,
24-bit LH2 time expansion, config assembly, OOTX decoders) and accumulates decoded events.
"""
from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass, field

import numpy as np

from scanmap.errors import ScanmapError
from scanmap.safeio import loads_json

from .ootx import OotxDecoder, OotxFrame

VALVE_VID = 0x28DE
PRODUCTS = {0x2300: "Tracker (2018)", 0x2022: "Tracker (2017)", 0x2101: "Watchman RF dongle",
            0x2102: "Index RF dongle", 0x2012: "Wired wand", 0x2000: "HMD IMU & LH"}
CODENAMES = {0x2300: "T20", 0x2022: "TR0", 0x2101: "WM0", 0x2102: "WW0", 0x2012: "WW0", 0x2000: "HMD"}

REPORT_IMU = 0x20
REPORT_LIGHT_21 = 0x21
REPORT_RF_1 = 0x23
REPORT_RF_2 = 0x24
REPORT_LIGHT_LH1 = 0x25
REPORT_LIGHT_LH2 = 0x28
REPORT_IMU_SCALES = 0x01
REPORT_CONFIG_LEN = 0x10
REPORT_CONFIG_DATA = 0x11
RF_GUESS_BLOCKS = 64                           # light blocks tried before an RF capture's unknown layout is decided
MAX_CONFIG_BYTES = 1 << 20                     # a device config is ~10 KB of JSON; more is a zlib bomb

ACC_LSB_G = 2.0 / 8192.0                       # 8 g full scale (acc range mode 2, as trackers and controllers report); the README's figure
# the gyro scale depends on the range mode the device reports: imu.gyro_lsb_rad
_IMU = struct.Struct("<6hIB")                  # 17 bytes per sample


@dataclass
class ImuSample:
    acc: tuple[int, int, int]
    gyro: tuple[int, int, int]
    timecode: int
    seq: int


def decode_imu(data: bytes) -> list[ImuSample]:
    """Report 0x20: id + 3 x {int16 acc[3], int16 gyro[3], uint32 timecode, uint8 seq}."""
    out = []
    for k in range(3):
        off = 1 + 17 * k
        if off + 17 > len(data):
            break
        v = _IMU.unpack_from(data, off)
        out.append(ImuSample(v[0:3], v[3:6], v[6], v[7]))
    return out


class ImuRing:
    """Keeps a sample only if it is newer than the last kept (int8 of the sequence difference > 0)."""

    def __init__(self):
        self.last_seq: int | None = None

    def accept(self, samples: list[ImuSample]) -> list[ImuSample]:
        out = []
        for s in sorted(samples, key=lambda s: s.seq if self.last_seq is None
                        else ((s.seq - self.last_seq + 128) & 0xFF)):
            if self.last_seq is None or ((s.seq - self.last_seq + 128) & 0xFF) - 128 > 0:
                out.append(s)
                self.last_seq = s.seq
        return out


def _light_slots(data: bytes, slots: int, fmt: str, empty_from: int) -> list[tuple[int, int, int]]:
    """Fixed-size (sensor, length, timestamp) slots after the report id; sensor >= empty_from = empty.
    A short report ends at its last whole slot."""
    size = struct.calcsize(fmt)
    out = []
    for k in range(slots):
        off = 1 + size * k
        if off + size > len(data):
            break
        s, length, ts = struct.unpack_from(fmt, data, off)
        if s < empty_from:
            out.append((s, length, ts))
    return out


def decode_light_lh1(data: bytes) -> list[tuple[int, int, int]]:
    """Report 0x25: 9 x {uint8 sensor, uint16 length, uint32 timestamp}; sensor > 0xFD = empty slot."""
    return _light_slots(data, 9, "<BHI", 0xFE)


def decode_light_21(data: bytes) -> list[tuple[int, int, int]]:
    """Report 0x21: 7 x {uint16 sensor, uint16 length, uint32 time}; sensor 0xFFFF = empty."""
    return _light_slots(data, 7, "<HHI", 0xFFFD)


@dataclass
class Lh2Event:
    """One LH2 raw word. kind "sync": ootx/gen set; kind "sweep": sensor/half_clock set."""
    kind: str
    channel: int
    time24: int
    sensor: int = -1
    ootx: int = 0
    gen: int = 0
    half_clock: int = 0


def decode_lh2_words(buf: bytes, channel: int = -1, strict_channel: bool = False) -> tuple[list[Lh2Event], int]:
    """The raw-mode-1 byte stream: channel bytes (bit 0 set, channel = b >> 4) and uint32 words.

    With `strict_channel`, a channel byte with bit 1 or 3 set (meaning unknown) ends the stream.
    Returns (events, number of bytes left undecoded).
    """
    i, end, out = 0, len(buf), []
    while i < end:
        b = buf[i]
        if b & 1:
            if strict_channel and b & 0x0A:
                return out, end - i
            channel = b >> 4
            i += 1
            continue
        if i + 4 > end:
            return out, end - i
        w = struct.unpack_from("<I", buf, i)[0]
        i += 4
        if w & 2:
            out.append(Lh2Event("sweep", channel, (w >> 3) & 0xFFFFFF, sensor=w >> 27, half_clock=(w >> 2) & 1))
        else:
            out.append(Lh2Event("sync", channel, (w >> 2) & 0xFFFFFF, ootx=(w >> 26) & 1, gen=(w >> 27) & 1))
    return out, 0


def decode_light_lh2(data: bytes) -> tuple[list[Lh2Event], int]:
    """Report 0x28 (raw mode 1): byte 1 = length, then channel bytes (bit 0 set) and uint32 words.

    Returns (events, number of leftover bytes that did not form a whole word).
    """
    if len(data) < 2:
        return [], len(data)
    return decode_lh2_words(bytes(data[2:min(len(data), 2 + data[1])]))


def decode_rf(data: bytes) -> list[tuple[int, bytes]]:
    """Reports 0x23 (one packet) / 0x24 (two; the second 29 bytes after the first's payload start).

    Packet = [time_hi, size, time_lo, payload of size - 1 bytes]; returns [(16-bit time, payload)].
    The payload is decoded by `watchman.decode_payload`.
    """
    if not data:
        return []
    starts = [1] if data[0] == REPORT_RF_1 else [1, 30]
    out = []
    for off in starts:
        if off + 3 > len(data):
            break
        t_hi, size, t_lo = data[off], data[off + 1], data[off + 2]
        payload = data[off + 3: min(len(data), off + 2 + size, off + 29)]
        out.append(((t_hi << 8) | t_lo, bytes(payload)))
    return out


class TimeUnwrapper:
    """Expands wrapping device tick counters (24- or 32-bit) into monotonic 64-bit ticks."""

    def __init__(self, bits: int):
        self.mod = 1 << bits
        self.last: int | None = None
        self.base = 0

    def __call__(self, v: int) -> int:
        if self.last is not None:
            d = (v - self.last) % self.mod
            if d >= self.mod // 2:      # earlier than the last one (reordered): no wrap
                d -= self.mod
            self.base += d
        else:
            self.base = v
        self.last = v
        return self.base


@dataclass
class DeviceStream:
    """Decoded data of one device, fed report by report from live USB or from a capture."""
    product_id: int = 0
    name: str = ""
    config: dict | None = None
    counts: dict = field(default_factory=dict)
    errors: list = field(default_factory=list)
    imu: list = field(default_factory=list)           # (t_host, timecode, ax, ay, az, gx, gy, gz)
    light_lh1: list = field(default_factory=list)     # (t_host, sensor, length, timestamp)
    lh2_sync: list = field(default_factory=list)      # (t_host, channel, ticks, ootx, gen)
    lh2_sweep: list = field(default_factory=list)     # (t_host, channel, sensor, ticks, half_clock)
    rf_packets: list = field(default_factory=list)    # (t_host, time16, payload)
    ootx: dict = field(default_factory=dict)          # channel -> OotxDecoder
    buttons: int = 0
    battery: int | None = None                        # RF devices: last battery byte (bit 7 charging)
    rf_mode: str | None = None                        # RF dongles: "raw0" / "raw1" / "raw2" as the host set it
    imu_scale_modes: tuple[int, int] | None = None    # (gyro, acc) range modes of feature report 0x01

    def __post_init__(self):
        self._ring = ImuRing()
        self._t24 = TimeUnwrapper(24)
        self._cfg_chunks: list[bytes] = []
        self._cfg_len: int | None = None
        self._last_sync: dict[int, int] = {}
        self._t32 = TimeUnwrapper(32)
        self._wm_ref: int | None = None
        self._rf_ignore = 0
        self._raw0_marks: tuple[int, int] | None = None     # (imu, light_lh1) rows before raw mode 0 began
        self._rf_held: list = []                             # payloads before the layout is known
        self._rf_votes = [0, 0, 0]                           # light blocks read cleanly as LH2, as LH1; tried

    def _count(self, key):
        self.counts[key] = self.counts.get(key, 0) + 1

    def handle_interrupt(self, t: float, endpoint: int, data: bytes) -> None:
        """One interrupt-IN transfer. Never raises on malformed data: counts it in `errors`."""
        if not data:
            self._count("empty")
            return
        rid = data[0]
        self._count(rid)
        try:
            if rid == REPORT_IMU:
                if len(data) < 52:
                    self.errors.append(f"short IMU report ({len(data)} bytes)")
                for s in self._ring.accept(decode_imu(data)):
                    self.imu.append((t, s.timecode) + tuple(s.acc) + tuple(s.gyro))
            elif rid == REPORT_LIGHT_LH1:
                for s, length, ts in decode_light_lh1(data):
                    self.light_lh1.append((t, s, length, ts))
            elif rid == REPORT_LIGHT_21:
                for s, length, ts in decode_light_21(data):
                    self.light_lh1.append((t, s, length, ts))
            elif rid == REPORT_LIGHT_LH2:
                events, left = decode_light_lh2(data)
                if left:
                    self.errors.append(f"LH2 report with {left} trailing byte(s)")
                for e in events:
                    self._lh2(t, e)
            elif rid in (REPORT_RF_1, REPORT_RF_2):
                for tt, payload in decode_rf(data):
                    self.rf_packets.append((t, tt, payload))
                    self._watchman(t, tt, payload)
            elif rid == 0x01:
                self.buttons += 1
        except (struct.error, IndexError, ValueError) as e:   # defensive: decoders are bounds-checked
            self.errors.append(f"report 0x{rid:02x}: {e}")

    def handle_host_write(self, wvalue: int, data: bytes) -> None:
        """A SET_REPORT the host sent (live: our own writes; capture: the control submits).

        The RF dongles' protocol switch (report 0xFF, command 0x87, length >= 6) sets the payload
        layout: byte 4 = 0 -> raw mode 0, else byte 7 = 1 -> raw mode 2, else raw mode 1. The first
        packets after a switch are of either layout and are skipped (10, as libsurvive does).
        """
        if wvalue == 0x03FF and len(data) >= 8 and data[1] == 0x87 and data[2] >= 6:
            mode = "raw0" if data[4] == 0 else "raw2" if data[7] == 1 else "raw1"
            if self.rf_mode == "raw0" and mode != "raw0" and self._raw0_marks is not None:
                # raw mode 0 was the startup before the host found Lighthouse 2 (libsurvive resets its
                # state there too): its samples are dropped so the device's span starts with raw mode 1
                n_imu, n_light = self._raw0_marks
                self._count(("watchman", "raw mode 0 startup dropped"))
                del self.imu[n_imu:], self.light_lh1[n_light:]
            if mode != "raw0":
                self._raw0_marks = None
            elif self.rf_mode != "raw0" or self._raw0_marks is None:
                self._raw0_marks = (len(self.imu), len(self.light_lh1))
            self.rf_mode = mode
            self._rf_ignore = 10
            self._rf_held, self._rf_votes = [], [0, 0, 0]     # held while the layout was unknown: of either
            self._count(("rf mode", self.rf_mode))

    def _watchman(self, t: float, time16: int, payload: bytes) -> None:
        """One RF-dongle packet payload (watchman v2): IMU sample, battery, buttons, light.

        The light is LH2 words in raw mode 1/2 and LH1 pulses (`watchman.decode_lh1_light`) in raw
        mode 0; with no mode switch seen the layout is inferred from the light (`_guess_rf_mode`).
        """
        from .watchman import decode_payload
        if self._rf_ignore > 0:
            self._rf_ignore -= 1
            self._count(("watchman", "skipped after mode switch"))
            return
        if self.rf_mode is None:
            self._guess_rf_mode(t, time16, payload)
            return
        w = decode_payload(time16, payload)
        if w.problem:
            # unknown metadata/input layouts (libsurvive drops the rest of such packets as well)
            self._count(("watchman", w.problem.split(" 0x")[0]))
        if w.heartbeat:
            return
        if w.imu is not None:
            tc = w.imu[0]
            ticks = self._t32(tc)
            if self._wm_ref is not None and ticks < self._wm_ref - 48_000_000:
                self._count(("watchman", "device clock restart"))
                self._wm_ref = None
            if self._wm_ref is None or ticks > self._wm_ref:
                self._wm_ref = ticks
                self.imu.append((t, tc) + tuple(w.imu[1:]))
        if w.battery is not None:
            self.battery = w.battery
        if w.buttons is not None:
            self.buttons += 1
        if w.light:
            if self._wm_ref is None:
                self._count(("watchman", "light before any IMU time"))
            else:
                from .watchman import packet_ticks
                ref = packet_ticks(time16, self._wm_ref)
                if self.rf_mode == "raw0":
                    self._watchman_lh1(t, w.light, ref)
                else:
                    self._watchman_lh2(t, w.light, ref)

    def _guess_rf_mode(self, t: float, time16: int, payload: bytes) -> None:
        """A capture that starts after the host's mode switch: the light blocks tell the layout. Payloads
        are held until RF_GUESS_BLOCKS light blocks have been tried both ways; the layout that reads
        cleanly (LH2: channel byte first, words to the last byte; LH1: pulses that pair) at least
        three times as often as the other is taken, and the held payloads are decoded with it."""
        from .watchman import decode_lh1_light, decode_payload
        self._rf_held.append((t, time16, payload))
        w = decode_payload(time16, payload)
        if w.light:
            events, left = decode_lh2_words(w.light, strict_channel=True)
            self._rf_votes[0] += not left and bool(events) and all(e.channel >= 0 for e in events)
            self._rf_votes[1] += not decode_lh1_light(w.light, 0)[1]
            self._rf_votes[2] += 1
        lh2, lh1, n = self._rf_votes
        if n < RF_GUESS_BLOCKS and len(self._rf_held) < 50 * RF_GUESS_BLOCKS:
            return
        held, self._rf_held, self._rf_votes = self._rf_held, [], [0, 0, 0]
        mode = "raw1" if lh2 >= 3 * max(lh1, 1) else "raw0" if lh1 >= 3 * max(lh2, 1) else None
        if mode is None:
            self._count(("watchman", "no mode switch seen, layout undecided"))
            return
        self.rf_mode = mode
        self._count(("rf mode", f"{mode} (from the light blocks: no switch seen)"))
        for args in held:
            self._watchman(*args)

    def _watchman_lh1(self, t: float, light: bytes, ref: int) -> None:
        from .watchman import decode_lh1_light
        pulses, problem = decode_lh1_light(light, ref)
        if problem:
            self._count(("watchman", problem))
        for sensor, rise, length in pulses:
            if length:
                self.light_lh1.append((t, sensor, length, rise))

    def _watchman_lh2(self, t: float, light: bytes, ref: int) -> None:
        from .watchman import fix_time24
        events, left = decode_lh2_words(light, strict_channel=True)
        if left:
            self._count(("watchman", "light bytes left"))
        for e in events:
            if e.channel < 0:
                # libsurvive drops these too; RF packets start a new word stream without a channel
                self._count(("watchman", "word before any channel byte"))
                continue
            self._lh2(t, e, fix_time24(e.time24, ref))

    def _lh2(self, t: float, e: Lh2Event, ticks: int | None = None) -> None:
        if e.channel < 0:
            self.errors.append("LH2 word before any channel byte")
            return
        if ticks is None:
            ticks = self._t24(e.time24)
        if e.kind == "sweep":
            self.lh2_sweep.append((t, e.channel, e.sensor, ticks, e.half_clock))
            return
        self.lh2_sync.append((t, e.channel, ticks, e.ootx, e.gen))
        # several sensors report the same sync: one OOTX bit per rotor turn (~20 ms apart)
        last = self._last_sync.get(e.channel)
        if last is not None and abs(ticks - last) < 400_000:
            return
        self._last_sync[e.channel] = ticks
        dec = self.ootx.setdefault(e.channel, OotxDecoder())
        dec.push(e.ootx)

    def handle_feature(self, data: bytes) -> None:
        """Response to a GET_REPORT of feature 0x10 (config length), 0x11 (a config chunk) or 0x01 (IMU ranges)."""
        if not data:
            return
        rid = data[0]
        self._count(("feature", rid))
        if rid == REPORT_CONFIG_LEN:
            self._cfg_chunks = []
            self._cfg_len = None
        elif rid == REPORT_IMU_SCALES and len(data) >= 3:
            # gyro 250 * 2^mode deg/s, acc 2 * 2^mode g full scale (libsurvive's survive_default_set_imu_scale_modes)
            self.imu_scale_modes = (data[1], data[2])
        elif rid == REPORT_CONFIG_DATA and len(data) >= 2:
            size = data[1]
            if size == 0:
                self._finish_config()
            else:
                self._cfg_chunks.append(bytes(data[2:2 + size]))
                if size < 0x3E:     # a short chunk is the last one
                    self._finish_config()

    def _finish_config(self) -> None:
        blob = b"".join(self._cfg_chunks)
        self._cfg_chunks = []
        if not blob:
            return
        try:
            text = zlib.decompressobj().decompress(blob, MAX_CONFIG_BYTES)
            self.config = loads_json(text.decode("utf-8", errors="replace"), "device config", expect=dict)
        except (zlib.error, ScanmapError) as e:
            self.errors.append(f"device config not decodable ({len(blob)} bytes): {e}")

    def take_rows(self, keep_syncs: int = 0) -> dict[str, list]:
        """The decoded rows taken out of the stream (`imu`, `light_lh1`, `lh2_sweep`, `rf_packets`, all `lh2_sync`
        but the last `keep_syncs`), so a long capture is held a part at a time. In raw mode 0 the rows from its
        start stay while it lasts: a switch to another mode drops them as the startup's."""
        n_imu, n_light = self._raw0_marks or (len(self.imu), len(self.light_lh1))
        n_sync = max(len(self.lh2_sync) - keep_syncs, 0)
        out = {"imu": self.imu[:n_imu], "light_lh1": self.light_lh1[:n_light], "lh2_sweep": self.lh2_sweep,
               "rf_packets": self.rf_packets, "lh2_sync": self.lh2_sync[:n_sync]}
        del self.imu[:n_imu], self.light_lh1[:n_light], self.lh2_sync[:n_sync]
        self.lh2_sweep, self.rf_packets = [], []
        if self._raw0_marks is not None:
            self._raw0_marks = (0, 0)
        return out

    def ootx_frames(self) -> dict[int, OotxFrame]:
        """Latest decoded OOTX frame per LH2 channel."""
        return {ch: d.frames[-1] for ch, d in self.ootx.items() if d.frames}

    def imu_array(self) -> np.ndarray:
        return np.asarray(self.imu, float).reshape(-1, 8)
