"""Replay of usbmon captures (libpcap, link type 220 LINUX_USB_MMAPPED, gzip or plain).

Every completed interrupt-IN transfer and every GET_REPORT feature response is handed to the
same `reports.DeviceStream` methods the live USB reader calls, so a capture exercises exactly the
live decoding path. Used by `--tracker pcap://capture.pcap.gz`.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

from scanmap.errors import ScanmapError

from .gzio import iter_file_chunks
from .reports import CODENAMES, VALVE_VID, DeviceStream

LINKTYPE_USB_LINUX_MMAPPED = 220
LINKTYPE_USB_LINUX = 189
_GLOBAL = struct.Struct("<IHHiIII")
_REC = struct.Struct("<IIII")
_USBMON = struct.Struct("<QBBBBHbbqiiII")     # first 40 bytes of the usbmon header
USBMON_HEADER = 64


@dataclass
class UsbPacket:
    t: float
    urb_id: int
    kind: str            # "S" submit, "C" complete, "E" error
    xfer: int            # 0 iso, 1 interrupt, 2 control, 3 bulk
    endpoint: int        # with direction bit 0x80
    device: int
    bus: int
    status: int
    setup: bytes         # 8 bytes for control submits, else b""
    data: bytes


@dataclass
class Capture:
    path: Path
    packets: int = 0
    warnings: list[str] = field(default_factory=list)
    devices: dict[tuple[int, int], DeviceStream] = field(default_factory=dict)
    t_first: float | None = None
    t_last: float | None = None

    @property
    def duration(self) -> float:
        return 0.0 if self.t_first is None else self.t_last - self.t_first


class _Buffer:
    """Bytes of a chunk stream with a read position: holds one chunk and the record that spans two."""

    def __init__(self, src):
        self.chunks = iter([src]) if isinstance(src, (bytes, bytearray, memoryview)) else iter(src)
        self.buf, self.pos, self.base = b"", 0, 0      # base: stream offset of buf[0]

    def have(self, n: int) -> bool:
        """True if `n` bytes are there from the read position (reading chunks as needed)."""
        while len(self.buf) - self.pos < n:
            more = next(self.chunks, None)
            if more is None:
                return False
            self.base += self.pos
            self.buf, self.pos = self.buf[self.pos:] + bytes(more), 0       # (the record spanning two)
        return True

    @property
    def offset(self) -> int:
        return self.base + self.pos


def iter_usbmon(src, warnings: list[str] | None = None) -> Iterator[UsbPacket]:
    """Packets of a decompressed pcap (bytes, or an iterable of byte chunks read as it goes: a capture is
    never held whole); stops (with a warning) at a damaged record."""
    warn = warnings.append if warnings is not None else (lambda m: None)
    b = _Buffer(src)
    if not b.have(_GLOBAL.size):
        raise ScanmapError(f"not a pcap capture: only {len(b.buf) - b.pos} bytes")
    head = b.buf[b.pos:b.pos + _GLOBAL.size]
    b.pos += _GLOBAL.size
    magic = struct.unpack_from("<I", head, 0)[0]
    if magic not in (0xA1B2C3D4, 0xA1B23C4D):
        raise ScanmapError(f"not a little-endian pcap capture (magic 0x{magic:08x})")
    tscale = 1e-9 if magic == 0xA1B23C4D else 1e-6
    _, _, _, _, _, snaplen, linktype = _GLOBAL.unpack_from(head, 0)
    if linktype not in (LINKTYPE_USB_LINUX_MMAPPED, LINKTYPE_USB_LINUX):
        raise ScanmapError(f"pcap link type {linktype} is not usbmon (220)")
    hdr = USBMON_HEADER if linktype == LINKTYPE_USB_LINUX_MMAPPED else 48
    t0 = None
    skipped = {}                 # one warning per kind of skipped record, with its count, at the end
    limit = max(snaplen, 65535)
    buf, pos = b.buf, b.pos
    while True:
        if len(buf) - pos < _REC.size:
            b.pos = pos
            if not b.have(_REC.size):
                break
            buf, pos = b.buf, b.pos
        ts, tfrac, incl, _orig = _REC.unpack_from(buf, pos)
        pos += _REC.size
        if incl > limit or len(buf) - pos < incl:
            b.pos = pos
            if incl > limit or not b.have(incl):
                warn(f"capture truncated or damaged at byte {b.offset} (record of {incl} bytes)")
                break
            buf, pos = b.buf, b.pos
        at, pos = pos, pos + incl
        if incl < hdr:
            skipped.setdefault("short usbmon record(s) skipped", [0, f"{incl} bytes"])[0] += 1
            continue
        t = ts + tfrac * tscale
        if t0 is None:
            t0 = t
        elif abs(t - t0) > 86400 * 7:
            skipped.setdefault("record(s) with implausible timestamp skipped", [0, f"{t:.0f} s"])[0] += 1
            continue
        urb, typ, xfer, ep, dev, bus, flag_setup, _flag_data, _s, _us, status, _length, _cap = \
            _USBMON.unpack_from(buf, at)
        setup = buf[at + 40:at + 48] if flag_setup == 0 else b""
        yield UsbPacket(t, urb, chr(typ) if 32 <= typ < 127 else "?", xfer, ep, dev, bus, status,
                        setup, buf[at + hdr:at + incl])
    for what, (n, first) in skipped.items():
        warn(f"{n} {what} (first: {first})")


def read_usbdevs(path: Path) -> dict[tuple[int, int], tuple[int, int, str]]:
    """The `.usbdevs` sidecar: `vid pid bus dev codename` per line (decimal)."""
    out = {}
    try:
        lines = path.read_text().splitlines()
    except OSError:
        return out
    for line in lines:
        p = line.split()
        if len(p) >= 4:
            try:
                vid, pid, bus, dev = (int(x) for x in p[:4])
            except ValueError:
                continue
            out[(bus, dev)] = (vid, pid, p[4] if len(p) > 4 else CODENAMES.get(pid, "UNK"))
    return out


class CaptureFeeder:
    """Hands a capture's packets, one at a time, to per-device `DeviceStream`s (the live USB handlers).

    Shared by the whole-file replay (`replay_bytes`) and the paced `pcap://` pose source, so both
    decode exactly as live USB does.
    """

    def __init__(self, cap: Capture, usbdevs: dict | None = None):
        self.cap, self.usbdevs = cap, usbdevs or {}
        self._submits: dict[int, bytes] = {}

    def feed(self, p: UsbPacket) -> DeviceStream:
        """Decode one packet; returns the stream of the device it belongs to."""
        cap = self.cap
        cap.packets += 1
        cap.t_first = p.t if cap.t_first is None else cap.t_first
        cap.t_last = p.t
        key = (p.bus, p.device)
        stream = cap.devices.get(key)
        if stream is None:
            vid, pid, code = self.usbdevs.get(key, (0, 0, ""))
            stream = cap.devices[key] = DeviceStream(product_id=pid, name=code or f"bus{p.bus}dev{p.device}")
        if p.kind == "S" and p.xfer == 2 and p.setup:
            self._submits[p.urb_id] = p.setup
            if p.setup[0] == 0x21 and p.setup[1] == 0x09 and p.data:     # SET_REPORT: mode switches
                stream.handle_host_write(struct.unpack_from("<H", p.setup, 2)[0], p.data)
            return stream
        if p.kind != "C" or p.status != 0 or not p.data:
            return stream
        if p.xfer == 1 and p.endpoint & 0x80:
            stream.handle_interrupt(p.t, p.endpoint, p.data)
        elif p.xfer == 2:
            setup = self._submits.pop(p.urb_id, b"")
            if len(setup) == 8:
                rtype, req, wvalue = setup[0], setup[1], struct.unpack_from("<H", setup, 2)[0]
                if rtype == 0xA1 and req == 0x01 and (wvalue >> 8) == 3:
                    stream.handle_feature(p.data)
                elif rtype == 0x80 and req == 0x06 and (wvalue >> 8) == 1 and len(p.data) >= 12:
                    vid, pid = struct.unpack_from("<HH", p.data, 8)
                    if vid == VALVE_VID and not stream.product_id:
                        stream.product_id = pid
                        if stream.name.startswith("bus"):
                            stream.name = CODENAMES.get(pid, stream.name)
        return stream


def replay_bytes(raw, path: Path | str = "<memory>",
                 usbdevs: dict | None = None, warnings: list[str] | None = None) -> Capture:
    """Decode a decompressed capture: bytes, or an iterable of byte chunks (see `iter_usbmon`)."""
    cap = Capture(Path(path), warnings=list(warnings or []))
    feeder = CaptureFeeder(cap, usbdevs)
    for p in iter_usbmon(raw, cap.warnings):
        feeder.feed(p)
    return cap


def capture_path(path: str | Path) -> Path:
    """The file of `pcap://FILE[?query]` (or a plain path)."""
    s = str(path).removeprefix("pcap://")
    return Path(s.split("?", 1)[0] if str(path).startswith("pcap://") else s)


class CaptureChunks:
    """The decompressed bytes of a capture file as chunks, read from the file each time it is iterated
    (a capture is never held whole); stream damage is appended to `problems` as it is met."""

    def __init__(self, path: Path, problems: list[str]):
        self.path, self.problems = path, problems
        self.counter = None         # a gzio.LineCounter: its `file` the open file (progress by its tell())

    def __iter__(self):
        return iter_file_chunks(self.path, self.problems, self.counter)


def open_capture(path: str | Path) -> tuple[CaptureChunks, dict, list[str], Path]:
    """(decompressed chunks, .usbdevs map, read problems (filled while reading), path) of a capture file."""
    p = capture_path(path)
    if not p.exists():
        raise ScanmapError(f"capture not found: {p}")
    if not p.is_file():
        raise ScanmapError(f"capture is not a file: {p}")
    side = Path(str(p) + ".usbdevs")
    chunks = CaptureChunks(p, [])
    return chunks, (read_usbdevs(side) if side.exists() else {}), chunks.problems, p


def iter_capture_parts(path: str | Path, part_s: float) -> Iterator[Capture]:
    """A capture decoded incrementally, as `replay_pcap` does: the same `Capture` is yielded every `part_s` s of
    capture time and once at the end, so the caller can take each device's rows out (`DeviceStream.take_rows`)
    and hold a part at a time. Read problems are in its `warnings` by the last yield."""
    chunks, usbdevs, _, p = open_capture(path)
    cap = Capture(p)
    chunks.problems = cap.warnings
    feeder, t_next = CaptureFeeder(cap, usbdevs), None
    try:
        for pk in iter_usbmon(chunks, cap.warnings):
            feeder.feed(pk)
            t_next = pk.t + part_s if t_next is None else t_next
            if pk.t >= t_next:
                t_next = pk.t + part_s
                yield cap
    except OSError as e:
        raise ScanmapError(f"cannot read capture {p}: {e.strerror}") from None
    yield cap


def replay_pcap(path: str | Path) -> Capture:
    """Decode a usbmon capture file (gzip tolerated, truncation and trailing junk warned about),
    reading it incrementally."""
    chunks, usbdevs, _, p = open_capture(path)
    cap = Capture(p)
    chunks.problems = cap.warnings
    feeder = CaptureFeeder(cap, usbdevs)
    try:
        for pk in iter_usbmon(chunks, cap.warnings):
            feeder.feed(pk)
    except OSError as e:
        raise ScanmapError(f"cannot read capture {p}: {e.strerror}") from None
    return cap
