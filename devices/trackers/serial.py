"""Tracker pose lines over a serial port (pyserial): the DIY Lighthouse receiver and a csv line format.

Address: ``serial:///dev/ttyACM0?baud=115200&format=diy|csv[&obj=0][&frame=NAME]`` (``frame`` names
the tracking frame for session.json, default ``lighthouse``); any pyserial URL works as
the port too (``serial://loop://?format=csv`` for tests).

``diy`` (vive-diy-position-sensor on a Teensy), tab separated::

    OBJ<n>  <time_ms>  <fix_level>  [x y z pos_delta  [qw qx qy qz]]

Positions in metres in the base station frame. Fix levels 0, 100, 200 and 500 are invalid; 800 is a
stale but valid fix and 1000 a full fix. Without a quaternion the rotation is identity and
``orientation`` is recorded as false in session.json.

``csv`` (custom bridges; the poses.csv row)::

    t,tx,ty,tz,qx,qy,qz,qw,valid

with t in seconds on the sender's clock. A header line starting with ``t,`` is skipped.

Garbage lines and lines longer than 512 bytes are counted and skipped (a warning every 100);
partial lines are kept until their newline arrives. A port that disappears raises DeviceError.
"""
from __future__ import annotations

import math
import time
from typing import Iterator
from urllib.parse import parse_qs, urlsplit

import numpy as np

from devices.trackers.base import PoseSample, PoseSource
from scanmap.errors import DeviceError, warn

MAX_LINE = 512
DIY_VALID_FIX = 800


def _T(t3, q_xyzw) -> np.ndarray | None:
    q = np.asarray(q_xyzw, float)
    n = float(np.linalg.norm(q))
    if not (np.all(np.isfinite(t3)) and math.isfinite(n)) or n < 1e-6:
        return None
    x, y, z, w = q / n
    T = np.eye(4)
    T[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                 [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                 [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]]
    T[:3, 3] = t3
    return T


def parse_diy_line(line: str) -> tuple[str, float, bool, np.ndarray | None, bool] | None:
    """-> (device_id, t_device_s, valid, T or None, has_orientation), or None if not a pose line."""
    f = line.strip().split("\t")
    if len(f) < 3 or not f[0].startswith("OBJ") or not f[0][3:].isdigit():
        return None
    try:
        t_ms = float(f[1])
        fix = int(f[2])
        vals = [float(x) for x in f[3:]]
    except ValueError:
        return None
    if not math.isfinite(t_ms):
        return None
    valid = fix >= DIY_VALID_FIX
    if len(vals) >= 8:
        T = _T(vals[:3], [vals[5], vals[6], vals[7], vals[4]])      # qw qx qy qz on the wire
        has_q = True
    elif len(vals) >= 4:
        T = _T(vals[:3], [0, 0, 0, 1.0])
        has_q = False
    elif len(vals) == 0:
        return f[0], t_ms / 1000, False, None, False
    else:
        return None
    if T is None:
        return None
    return f[0], t_ms / 1000, valid, T, has_q


def parse_csv_line(line: str) -> tuple[float, bool, np.ndarray] | None:
    """``t,tx,ty,tz,qx,qy,qz,qw,valid`` -> (t, valid, T) or None."""
    f = line.strip().split(",")
    if len(f) != 9:
        return None
    try:
        v = [float(x) for x in f[:8]]
        valid = int(f[8]) != 0
    except ValueError:
        return None
    if not math.isfinite(v[0]):
        return None
    T = _T(v[1:4], v[4:8])
    if T is None:
        return None
    return v[0], valid, T


class SerialPoseSource(PoseSource):
    name = "serial"

    def __init__(self, port: str, baud: int = 115200, fmt: str = "diy", obj: int | None = 0,
                 timeout: float = 0.2, stale_after: float = 2.0, clock=time.monotonic):
        super().__init__(clock)
        if fmt not in ("diy", "csv"):
            raise DeviceError(f"serial tracker format must be diy or csv, got {fmt!r}")
        self.port, self.baud, self.fmt, self.obj = port, baud, fmt, obj
        self.timeout, self.stale_after = timeout, stale_after
        self.bad_lines = 0
        self.has_orientation = None
        self._ser = None

    @classmethod
    def from_url(cls, url: str) -> "SerialPoseSource":
        u = urlsplit(url)
        q = parse_qs(u.query)
        port = (u.netloc + u.path) if u.netloc else u.path
        if "://" in url[len("serial://"):]:            # serial://loop://?... : a pyserial URL as port
            port = url[len("serial://"):].split("?", 1)[0]
        if not port:
            raise DeviceError(f"serial tracker address has no port: {url!r}")
        try:
            baud = int(q.get("baud", ["115200"])[0])
            obj = q.get("obj", ["0"])[0]
            obj_i = None if obj in ("any", "") else int(obj)
        except ValueError:
            raise DeviceError(f"bad baud or obj in {url!r}") from None
        src = cls(port, baud, q.get("format", ["diy"])[0], obj_i)
        src.tracking_frame = q.get("frame", [src.tracking_frame])[0]
        return src

    def describe(self) -> dict:
        return {**super().describe(), "port": self.port, "baud": self.baud, "format": self.fmt,
                "obj": self.obj, "orientation": self.has_orientation}

    def set_reference(self, serial: str) -> bool:
        """DIY lines name their object: the reference is another object of the same receiver ("OBJ1" or "1")."""
        if self.fmt != "diy":
            raise DeviceError("serial csv lines carry one tracker; a reference tracker needs format=diy")
        self.reference = f"OBJ{serial}" if str(serial).isdigit() else str(serial)
        return True

    def open(self) -> "SerialPoseSource":
        import serial

        try:
            self._ser = serial.serial_for_url(self.port, baudrate=self.baud, timeout=self.timeout)
        except (serial.SerialException, OSError, ValueError) as e:
            raise DeviceError(f"cannot open serial tracker {self.port}: {e}") from None
        try:
            # lines the OS buffered while nobody was reading are stale: their host stamps would lie
            self._ser.reset_input_buffer()
        except Exception:  # noqa: BLE001 - some pyserial URL handlers do not support it
            pass
        return self

    def close(self) -> None:
        if self._ser is not None:
            try:
                self._ser.close()
            except Exception:       # noqa: BLE001 - closing a vanished port may raise anything
                pass
            self._ser = None

    def _read(self) -> bytes:
        import serial

        try:
            n = self._ser.in_waiting
            return self._ser.read(max(1, min(n, 65536)))
        except (serial.SerialException, OSError, TypeError, AttributeError) as e:
            raise DeviceError(f"serial tracker {self.port} disappeared: {e}") from None

    def _bad(self, line: bytes) -> None:
        self.bad_lines += 1
        if self.bad_lines % 100 == 1:
            warn(f"serial tracker {self.port}: skipping unparseable line {line[:60]!r} ({self.bad_lines} so far)")

    def lines(self) -> Iterator[tuple[float, list[bytes]]]:
        """(t_host of the read, complete lines it finished) for every read that completed lines."""
        if self._ser is None:
            raise DeviceError("serial tracker is not open")
        buf = b""
        last_data = self.clock()
        while True:
            chunk = self._read()
            now = self.clock()
            if not chunk:
                if now - last_data > self.stale_after and self.stale_after > 0:
                    raise DeviceError(f"serial tracker {self.port}: no data for {now - last_data:.1f} s")
                continue
            last_data = now
            buf += chunk
            if b"\n" not in buf:
                if len(buf) > MAX_LINE:
                    self._bad(buf)
                    buf = b""
                continue
            *complete, buf = buf.split(b"\n")
            if len(buf) > MAX_LINE:
                self._bad(buf)
                buf = b""
            good = []
            for ln in complete:
                if len(ln) > MAX_LINE:
                    self._bad(ln)
                else:
                    good.append(ln)
            if good:
                yield now, good

    def _parse(self, raw: bytes):
        try:
            line = raw.decode("ascii").strip()
        except UnicodeDecodeError:
            self._bad(raw)
            return None
        if not line or (self.fmt == "csv" and line.startswith("t,")):
            return None
        if self.fmt == "csv":
            r = parse_csv_line(line)
            if r is None:
                self._bad(raw)
                return None
            t_dev, valid, T = r
            return f"serial:{self.port}", t_dev, valid, T
        r = parse_diy_line(line)
        if r is None:
            self._bad(raw)
            return None
        dev, t_dev, valid, T, has_q = r
        if self.obj is not None and dev != f"OBJ{self.obj}" and dev != self.reference:
            return None
        if T is None:
            T, valid = np.eye(4), False
        elif valid:
            self.has_orientation = has_q
        return dev, t_dev, valid, T

    def samples(self) -> Iterator[PoseSample]:
        """Lines that arrive in one read share its host time; they are back-dated by their device-time
        differences to the last one (or spread evenly since the previous read when the device times
        are not usable), so host stamps stay strictly increasing."""
        prev = -np.inf
        for t_read, raws in self.lines():
            parsed = [p for p in (self._parse(r) for r in raws) if p is not None]
            if not parsed:
                continue
            n = len(parsed)
            t_dev = np.array([p[1] for p in parsed])
            back = t_dev[-1] - t_dev
            if n > 1 and not (np.all(np.diff(t_dev) > 0) and back[0] < 0.5):
                span = min(t_read - prev, 0.5) if np.isfinite(prev) else 0.0
                back = np.linspace(span, 0.0, n + 1)[1:] if span > 0 else np.zeros(n)
            for (dev, td, valid, T), b in zip(parsed, back):
                t = max(t_read - float(b), prev + 1e-5)
                prev = t
                yield PoseSample(t, T, valid, dev, td, reference=self.reference is not None and dev == self.reference)
