"""PCIC protocol V3 over TCP (ifm O3D3xx, default port 50010): framing and a client.

Frame: ``<4-digit ticket>L<9-digit length>\\r\\n<ticket><content>\\r\\n`` where the length counts the
second ticket, the content and the trailing CRLF. Tickets: 0000 asynchronous result, 0001
asynchronous error, 0010 asynchronous notification (0020 is O3R algo-debug output); commands use
any other 4-digit ticket and the reply repeats it. Replies start with ``*`` ok, ``!``
application-level error, ``?`` invalid parameter id or syntax error.

Where each fact was checked (ifm's own sources, read 2026-12-13; facts only, no code taken):

* Port 50010 (device parameter ``PcicTcpPort``) -- ifm/libo3d3xx
  ``modules/camera/src/libo3d3xx_camera/camera.cpp`` (DEFAULT_PCIC_PORT), ifm/ifm3d
  ``modules/device/src/libifm3d_device/device.cpp`` and ``modules/framegrabber/src/frame_grabber_impl.hpp``.
* 16-byte header (ticket at 0-4, ``L``, 9 length digits at 5-14, CRLF), length = 4 + content + 2,
  reserved tickets 0000/0001/0010/0020, commands on 1000-9999 (ifm3d uses 1000 ``c``, 1001 ``t``,
  1002 ``p`` and 1100+ for others), reply codes ``*``/``!``/``?`` -- ifm3d
  ``modules/framegrabber/src/frame_grabber_impl.hpp``; ifm/o3d3xx-python ``o3d3xx/pcic/client.py``.
* ``p<hex digit>`` is a bit mask: bit 0 asynchronous results, bit 1 asynchronous errors (0001),
  bit 2 asynchronous notifications (0010), bit 3 O3R algo debug; ``p0`` stops output -- ifm3d
  ``frame_grabber_impl.hpp`` (calculate_async_command, sent to O3D devices too); ``p0``/``p1``
  around ``c`` -- o3d3xx-python ``o3d3xx/pcic/image_client.py``.
* Asynchronous error / notification content: 9 digits (error code / message id), then optionally
  ``:`` and a text -- ifm3d ``frame_grabber_impl.hpp`` (async_error_handler, async_notification_handler).
* ``t`` software trigger, reply ``*`` then the result on ticket 0000 -- ifm3d ``frame_grabber_impl.hpp``.
* ``c<9-digit length of the JSON><JSON>`` sets the result schema; the O3D schema layout is
  ``{"layouter": "flexible", "format": {"dataencoding": "ascii"}, "elements": [...]}`` with a
  ``string`` element ``star`` (id ``start_string``) first, ``blob`` elements by id
  (``distance_image``, ``normalized_amplitude_image``, ``amplitude_image``, ``confidence_image``,
  ``x_image``/``y_image``/``z_image``, ``all_unit_vector_matrices``, ``extrinsic_calibration``,
  ``intrinsic_calibration``, ``inverse_intrinsic_calibration``) and a ``string`` ``stop`` (id
  ``end_string``) last -- ifm3d ``modules/framegrabber/src/libifm3d_framegrabber/schema.cpp``
  (make_schema), o3d3xx-python ``image_client.py``. ifm3d always adds confidence and extrinsics on
  O3D; the intrinsic chunks need O3D firmware >= 1.23.0 and the inverse intrinsics >= 1.30.4123
  (ifm3d ``device.cpp``), hence :func:`schema_without_intrinsics` as a fallback.
* A result is ``star`` + chunks + ``stop`` before the CRLF -- ifm3d ``frame_grabber_impl.hpp``
  (image_handler), o3d3xx-python ``image_client.py``.
* ``V?`` protocol version, reply like ``03 01 04`` -- o3d3xx-python ``tests/test_pcic.py``.
* ``I<id>?`` (last image) is NOT confirmed for the O3D in these four repositories; ifm's O2x5xx
  library (ifm/o2x5xx-python) documents ``I<2-digit id>?`` there. :meth:`PcicClient.last_image`
  is kept for the simulator and is unverified on a real O3D.

Robustness: every socket operation has a timeout (a stalled peer raises :class:`PcicTimeout`), the
length field is bounded by ``max_frame`` before any buffer is allocated, and framing errors raise
:class:`PcicError` (the caller reconnects; resynchronising inside a TCP stream after a corrupt
length is not reliable).
"""
from __future__ import annotations

import json
import re
import socket
import time
from collections import deque
from dataclasses import dataclass
from typing import Iterator

from scanmap.errors import DeviceError

DEFAULT_PORT = 50010
MAX_FRAME = 64 << 20          # bytes; a 100k-mode frame with every chunk is ~2 MiB
TICKET_RESULT = b"0000"
TICKET_ERROR = b"0001"
TICKET_NOTIFY = b"0010"
TICKET_ALGO_DEBUG = b"0020"
OUTPUT_RESULTS, OUTPUT_ERRORS, OUTPUT_NOTIFICATIONS = 1, 2, 4      # bits of the ``p`` command
_HEADER = re.compile(rb"^(\d{4})L(\d{9})\r\n$")

# the result schema asked for: radial distance, amplitude, confidence and the calibration chunks
DEFAULT_SCHEMA = {
    "layouter": "flexible",
    "format": {"dataencoding": "ascii"},
    "elements": [
        {"type": "string", "value": "star", "id": "start_string"},
        {"type": "blob", "id": "distance_image"},
        {"type": "blob", "id": "normalized_amplitude_image"},
        {"type": "blob", "id": "confidence_image"},
        {"type": "blob", "id": "extrinsic_calibration"},
        {"type": "blob", "id": "intrinsic_calibration"},
        {"type": "blob", "id": "inverse_intrinsic_calibration"},
        {"type": "string", "value": "stop", "id": "end_string"},
    ],
}
_INTRINSIC_IDS = ("intrinsic_calibration", "inverse_intrinsic_calibration")


def schema_without_intrinsics(schema: dict) -> dict:
    """The schema minus the intrinsic chunks (O3D firmware older than 1.23 refuses them)."""
    out = dict(schema)
    out["elements"] = [e for e in schema.get("elements", []) if e.get("id") not in _INTRINSIC_IDS]
    return out


def output_command(results: bool, errors: bool = False, notifications: bool = False) -> str:
    """``p<hex>``: which asynchronous outputs the device sends."""
    mask = (OUTPUT_RESULTS if results else 0) | (OUTPUT_ERRORS if errors else 0) | \
        (OUTPUT_NOTIFICATIONS if notifications else 0)
    return "p%X" % mask


class PcicError(DeviceError):
    """Protocol violation or lost connection on a PCIC link."""


class PcicTimeout(PcicError):
    """The peer sent nothing within the timeout."""


def encode_frame(ticket: bytes | str | int, content: bytes) -> bytes:
    t = ticket if isinstance(ticket, bytes) else (f"{int(ticket):04d}".encode() if isinstance(ticket, int) else ticket.encode())
    if len(t) != 4 or not t.isdigit():
        raise PcicError(f"PCIC ticket must be 4 digits, got {t!r}")
    return b"%sL%09d\r\n%s" % (t, len(content) + 6, t) + content + b"\r\n"


def parse_header(header: bytes, max_frame: int = MAX_FRAME) -> tuple[bytes, int]:
    """16-byte frame header -> (ticket, length of the rest). Raises PcicError."""
    m = _HEADER.match(header)
    if not m:
        raise PcicError(f"bad PCIC frame header {header[:16]!r}")
    n = int(m.group(2))
    if n < 6 or n > max_frame:
        raise PcicError(f"PCIC frame length {n} outside [6, {max_frame}] (ticket {m.group(1).decode()})")
    return m.group(1), n


def split_frame(header_ticket: bytes, body: bytes | bytearray | memoryview) -> memoryview:
    """Check ``<ticket>...\\r\\n`` and return the content between them (a view)."""
    mv = memoryview(body)
    if bytes(mv[:4]) != header_ticket or bytes(mv[-2:]) != b"\r\n":
        raise PcicError(f"PCIC frame body does not repeat ticket {header_ticket!r} or lacks CRLF "
                        f"(starts {bytes(mv[:8])!r}, ends {bytes(mv[-4:])!r})")
    return mv[4:-2]


class FrameSocket:
    """Reads whole PCIC frames from a socket with bounded allocation and timeouts."""

    def __init__(self, sock: socket.socket, timeout: float = 2.0, max_frame: int = MAX_FRAME):
        self.sock = sock
        self.timeout = timeout
        self.max_frame = max_frame
        sock.settimeout(timeout)
        self.bytes_in = 0

    def _read_exact(self, buf: memoryview) -> None:
        got = 0
        n = len(buf)
        deadline = time.monotonic() + self.timeout
        while got < n:
            try:
                k = self.sock.recv_into(buf[got:], n - got)
            except socket.timeout:
                raise PcicTimeout(f"PCIC peer stalled: {got} of {n} bytes after {self.timeout:.1f} s") from None
            except OSError as e:
                raise PcicError(f"PCIC connection lost: {e}") from None
            if k == 0:
                raise PcicError(f"PCIC connection closed by peer ({got} of {n} bytes read)")
            got += k
            if got < n and time.monotonic() > deadline + self.timeout * 4:
                # a peer that trickles a byte at a time never triggers socket.timeout
                raise PcicTimeout(f"PCIC peer too slow: {got} of {n} bytes")
        self.bytes_in += n

    def read_frame(self) -> tuple[bytes, memoryview]:
        """-> (ticket, content). Raises PcicTimeout / PcicError."""
        hb = bytearray(16)
        self._read_exact(memoryview(hb))
        ticket, n = parse_header(bytes(hb), self.max_frame)
        body = bytearray(n)
        self._read_exact(memoryview(body))
        return ticket, split_frame(ticket, body)

    def send(self, data: bytes) -> None:
        try:
            self.sock.sendall(data)
        except socket.timeout:
            raise PcicTimeout("PCIC send stalled") from None
        except OSError as e:
            raise PcicError(f"PCIC connection lost while sending: {e}") from None


@dataclass
class AsyncMessage:
    """An asynchronous error (0001) or notification (0010): 9 digits, then ``:text`` if any."""
    ticket: bytes
    content: bytes

    @property
    def code(self) -> int | None:
        head = self.content[:9]
        return int(head) if len(head) == 9 and head.isdigit() else None

    @property
    def text(self) -> str:
        rest = self.content[9:]
        return rest[1:].decode("latin-1", "replace") if rest[:1] == b":" else ""


class PcicClient:
    """One PCIC connection. ``results()`` yields (t_host, content) for every asynchronous result.

    Asynchronous errors (0001) and notifications (0010) are kept in ``self.messages`` (bounded).
    """

    def __init__(self, host: str, port: int = DEFAULT_PORT, *, timeout: float = 2.0,
                 max_frame: int = MAX_FRAME, clock=time.monotonic):
        self.host, self.port = host, port
        self.timeout = timeout
        self.max_frame = max_frame
        self.clock = clock
        self._fs: FrameSocket | None = None
        self._ticket = 1000
        self._pending: deque = deque(maxlen=4)        # results that arrived while awaiting a reply
        self.messages: deque = deque(maxlen=100)

    # -- connection --------------------------------------------------------------------------
    def connect(self) -> "PcicClient":
        self.close()
        try:
            sock = socket.create_connection((self.host, self.port), timeout=self.timeout)
        except OSError as e:
            raise PcicError(f"cannot connect to PCIC at {self.host}:{self.port}: {e}") from None
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._fs = FrameSocket(sock, self.timeout, self.max_frame)
        return self

    def close(self) -> None:
        if self._fs is not None:
            try:
                self._fs.sock.close()
            except OSError:
                pass
            self._fs = None

    def __enter__(self):
        return self.connect() if self._fs is None else self

    def __exit__(self, *exc):
        self.close()

    @property
    def bytes_in(self) -> int:
        return self._fs.bytes_in if self._fs else 0

    # -- commands ----------------------------------------------------------------------------
    def command(self, cmd: bytes | str) -> bytes:
        """Send a command, return the reply content; results arriving meanwhile are queued."""
        if self._fs is None:
            raise PcicError("PCIC client is not connected")
        cmd = cmd.encode() if isinstance(cmd, str) else cmd
        self._ticket = self._ticket + 1 if self._ticket < 9999 else 1000
        ticket = b"%04d" % self._ticket
        self._fs.send(encode_frame(ticket, cmd))
        for _ in range(1000):
            t, content = self._fs.read_frame()
            if t == ticket:
                return bytes(content)
            self._dispatch(t, content)
        raise PcicError(f"no reply to PCIC command {cmd[:20]!r}")

    def _dispatch(self, ticket: bytes, content: memoryview) -> None:
        if ticket == TICKET_RESULT:
            self._pending.append((self.clock(), bytes(content)))
        else:
            self.messages.append(AsyncMessage(ticket, bytes(content[:1000])))

    def _ok(self, cmd: bytes | str) -> None:
        reply = self.command(cmd)
        if reply[:1] != b"*":
            c = cmd if isinstance(cmd, str) else cmd[:30].decode("latin-1")
            raise PcicError(f"PCIC command {c[:30]!r} refused: {reply[:40]!r}")

    def output(self, on: bool, *, errors: bool = False, notifications: bool = False) -> None:
        """``p``: results on/off, optionally with asynchronous errors and notifications."""
        self._ok(output_command(on, errors and on, notifications and on))

    def set_schema(self, schema: dict | None = None) -> None:
        js = json.dumps(schema or DEFAULT_SCHEMA, separators=(",", ":")).encode()
        self._ok(b"c%09d" % len(js) + js)

    def trigger(self) -> None:
        self._ok("t")

    def last_image(self, image_id: int = 0) -> bytes:
        """``I<id>?``: the last result again (content), e.g. to read calibration while output is off."""
        reply = self.command(b"I%02d?" % image_id if image_id else b"I?")
        if reply[:1] in (b"!", b"?"):
            raise PcicError(f"camera has no last image: {reply[:20]!r}")
        return reply

    def protocol_version(self) -> str:
        return self.command("V?").decode("latin-1").strip()

    # -- results -----------------------------------------------------------------------------
    def next_result(self) -> tuple[float, bytes]:
        """Block (up to the timeout) for the next asynchronous result -> (t_host, content)."""
        if self._pending:
            return self._pending.popleft()
        if self._fs is None:
            raise PcicError("PCIC client is not connected")
        while True:
            t, content = self._fs.read_frame()
            if t == TICKET_RESULT:
                return self.clock(), content
            self._dispatch(t, content)

    def results(self) -> Iterator[tuple[float, bytes]]:
        while True:
            yield self.next_result()


def parse_address(addr: str) -> tuple[str, int]:
    """``ifm://HOST[:PORT]`` -> (host, port)."""
    if not addr.startswith("ifm://"):
        raise DeviceError(f"camera address must look like ifm://HOST[:PORT], got {addr!r}")
    rest = addr[len("ifm://"):].rstrip("/")
    if not rest:
        raise DeviceError(f"camera address has no host: {addr!r}")
    if rest.startswith("["):                      # [ipv6]:port
        host, _, port = rest[1:].partition("]")
        port = port.lstrip(":")
    elif rest.count(":") == 1:
        host, port = rest.split(":")
    else:
        host, port = rest, ""
    try:
        p = int(port) if port else DEFAULT_PORT
    except ValueError:
        raise DeviceError(f"bad PCIC port in {addr!r}") from None
    if not 0 < p < 65536:
        raise DeviceError(f"PCIC port out of range in {addr!r}")
    return host, p
