"""`usb[://SERIAL]` pose source for `scanmap record`: live USB reports -> per-cycle solved poses.

Base-station poses and calibration come from a libsurvive config file: the `calibration` argument,
else $SCANMAP_LIGHTHOUSE_CALIBRATION, else ~/.config/libsurvive/config.json, else ./config.json.
"""
from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Iterator

import numpy as np

from devices.trackers.base import PoseSample, PoseSource
from scanmap.errors import DeviceError, ScanmapError

from .basestation import load_basestations
from .model import object_from_config
from .replay import measurements_from_stream
from .solver import CycleSolver, SolverConfig

_KEEP_SYNCS = 256
SILENT_S = 2.0


def find_calibration(explicit: str | Path | None = None) -> Path:
    cands = [explicit, os.environ.get("SCANMAP_LIGHTHOUSE_CALIBRATION"),
             Path.home() / ".config" / "libsurvive" / "config.json", Path("config.json")]
    for c in cands:
        if c and Path(c).is_file():
            return Path(c)
    raise DeviceError("no base-station calibration for the USB Lighthouse tracker: pass a libsurvive "
                      "config.json (set SCANMAP_LIGHTHOUSE_CALIBRATION or ~/.config/libsurvive/config.json)")


def take_measurements(st, stations, obj, clocks: dict | None = None):
    """The measurements of a stream's pending LH2 sweeps; consumed sweeps are dropped from the stream.
    `clocks`: the stream's device clock, kept from call to call (`replay.measurements_from_stream`).

    A few syncs stay to anchor the next sweeps; the IMU and RF packet lists are bounded and LH1 pulses
    (not solved live) are not kept, so a session of hours holds no more than a few seconds of data.
    Live USB and capture replay (`pcap://`) both go through this and `solve_pending`.
    """
    m = measurements_from_stream(st, stations, obj, clocks)
    st.lh2_sweep = []
    st.lh2_sync = st.lh2_sync[-_KEEP_SYNCS:]
    st.imu = st.imu[-2000:]
    st.rf_packets = st.rf_packets[-2000:]
    st.light_lh1 = []
    return m


def solve_pending(solver: CycleSolver, meas):
    """One CycleResult for the measurements of one window, or None when none survive the filter."""
    t, lh, s, ax, ang = solver.filter(*meas)
    if len(t) == 0:
        return None
    return solver.solve(t, lh, s, ax, ang)


class UsbLighthouseSource(PoseSource):
    name = "lighthouse-usb"
    tracking_frame = "lighthouse"

    def __init__(self, serial: str | None = None, calibration: str | Path | None = None,
                 cfg: SolverConfig | None = None, opener=None, clock=time.monotonic, frame: str = "head"):
        super().__init__(clock)
        self.serial, self.calibration, self.cfg, self.frame = serial, calibration, cfg or SolverConfig(), frame
        self._opener = opener
        self.tracker = None
        self.stations = []
        self.obj = None
        self.solver = None

    def open(self) -> "UsbLighthouseSource":
        self.stations = load_basestations(find_calibration(self.calibration))
        if not any(b.T_world_lh is not None for b in self.stations):
            raise DeviceError("the base-station calibration file gives no station poses")
        if self._opener is not None:
            self.tracker = self._opener(self.serial)
        else:
            from .usb import open_tracker
            self.tracker = open_tracker(self.serial)
        if self.tracker.stream.config is None:
            raise DeviceError(f"{self.tracker.info.name}: no device config read")
        self.obj = object_from_config(self.tracker.info.codename, self.tracker.stream.config, self.frame)
        self.solver = CycleSolver(self.obj, self.stations, self.cfg)
        self._clocks = {}
        return self

    def _take(self):
        return take_measurements(self.tracker.stream, self.stations, self.obj, self._clocks)

    def samples(self) -> Iterator[PoseSample]:
        if self.tracker is None:
            self.open()
        device_id = self.tracker.info.serial or self.obj.serial
        last_data = self.clock()
        while True:
            if self.tracker.poll(self.cfg.cycle_s):
                last_data = self.clock()
            elif self.clock() - last_data > SILENT_S:
                # a device that stops sending is as good as gone: let the recorder reconnect
                raise DeviceError(f"{self.tracker.info.name}: no reports for {SILENT_S:.0f} s")
            r = solve_pending(self.solver, self._take())
            if r is not None:
                yield PoseSample(r.t, r.T_world_obj, bool(r.valid), device_id)

    def close(self) -> None:
        if self.tracker is not None:
            self.tracker.close()
            self.tracker = None

    def describe(self) -> dict:
        d = {"kind": self.name, "tracking_frame": self.tracking_frame, "pose_frame": self.frame,
             "base_stations": [{"channel": b.channel, "id": b.id} for b in self.stations]}
        if self.tracker is not None:
            d.update(serial=self.tracker.info.serial, product=self.tracker.info.name)
        return d


class PcapLighthouseSource(PoseSource):
    """`pcap://CAPTURE.pcap.gz[?pace=1&calibration=FILE.json&device=SERIAL&loop=0]` for `scanmap record`.

    Replays a usbmon capture through the live path: every packet goes to the same `DeviceStream`
    handlers as live USB (`pcap.CaptureFeeder`), and every `cycle_s` of capture time the pending sweeps
    are solved by the same `CycleSolver` (`take_measurements` / `solve_pending`).

    Samples are stamped on the host clock: ``t_host = t_open + (t_capture - t_capture_first) / pace``,
    ``t_device`` = the capture time. ``pace=1`` (default) replays in real time (the source sleeps until
    each sample's stamp), ``pace=2`` twice as fast, ``pace=0`` as fast as possible (stamps as pace=1).
    Base stations: ``calibration=`` (relative to the current directory or to the capture's folder),
    else ``CAPTURE.json`` beside the capture, else the chain of `find_calibration`. The device:
    ``device=`` (codename or serial), else the first device with a config whose sweeps are seen.
    At the end of the capture the stream ends; reopening raises DeviceError (the recorder records the
    gap) unless ``loop=1``, which replays the capture again.
    """

    name = "lighthouse-pcap"
    tracking_frame = "lighthouse"

    def __init__(self, path: str | Path, calibration: str | Path | None = None, pace: float = 1.0,
                 device: str | None = None, loop: bool = False, cfg: SolverConfig | None = None,
                 clock=time.monotonic, sleep=time.sleep, frame: str = "head"):
        super().__init__(clock)
        self.path, self.calibration, self.pace, self.device = Path(path), calibration, float(pace), device
        self.loop, self.cfg, self.frame, self._sleep = loop, cfg or SolverConfig(), frame, sleep
        if self.pace < 0 or not np.isfinite(self.pace):
            raise DeviceError(f"pcap source: pace must be >= 0, got {pace}")
        self.stations = []
        self.obj = None
        self.solver = None
        self.stream = None
        self.warnings: list[str] = []
        self._packets = None
        self._ended = False
        self._raw = None

    @classmethod
    def from_url(cls, url: str, **kw) -> "PcapLighthouseSource":
        from urllib.parse import parse_qs
        rest = url.removeprefix("pcap://")
        path, _, query = rest.partition("?")
        if not path:
            raise DeviceError("pcap:// needs a capture file: pcap://CAPTURE.pcap.gz[?pace=0]")
        q = {k: v[-1] for k, v in parse_qs(query).items()}
        unknown = set(q) - {"pace", "calibration", "device", "loop"}
        if unknown:
            raise DeviceError(f"pcap source: unknown option(s) {', '.join(sorted(unknown))} "
                              "(use pace=, calibration=, device=, loop=)")
        try:
            pace = float(q.get("pace", "1"))
        except ValueError:
            raise DeviceError(f"pcap source: pace={q['pace']!r} is not a number") from None
        return cls(path, calibration=q.get("calibration"), pace=pace, device=q.get("device"),
                   loop=q.get("loop", "0") not in ("0", "", "false", "no"), **kw)

    def _calibration_path(self) -> Path:
        if self.calibration:
            for c in (Path(self.calibration), self.path.parent / self.calibration):
                if c.is_file():
                    return c
            raise DeviceError(f"pcap source: calibration file not found: {self.calibration}")
        side = Path(str(self.path) + ".json")
        return side if side.is_file() else find_calibration(None)

    def open(self) -> "PcapLighthouseSource":
        from .pcap import Capture, CaptureFeeder, iter_usbmon, open_capture
        if self._ended and not self.loop:
            raise DeviceError(f"capture {self.path.name} ended")
        self.stations = load_basestations(self._calibration_path())
        if not any(b.T_world_lh is not None for b in self.stations):
            raise DeviceError("the base-station calibration file gives no station poses")
        if self._raw is None:
            try:
                self._raw, usbdevs, problems, _ = open_capture(self.path)
            except ScanmapError as e:
                raise DeviceError(str(e)) from None
            self._usbdevs = usbdevs
            self.warnings = problems          # (the stream's damage is added as it is read)
        cap = Capture(self.path, warnings=self.warnings)
        self._feeder = CaptureFeeder(cap, self._usbdevs)
        self._packets = iter_usbmon(self._raw, cap.warnings)
        self.stream, self.obj, self.solver = None, None, None
        self._ended = False
        return self

    def _matches(self, st) -> bool:
        if st.config is None:
            return False
        if self.device is None:
            return True
        return self.device in (st.name, str(st.config.get("device_serial_number", "")))

    def samples(self) -> Iterator[PoseSample]:
        if self._packets is None:
            self.open()
        t_open = self.clock()
        t_cap0 = None
        t_next = None
        scale = 1.0 / self.pace if self.pace > 0 else 1.0
        for p in self._packets:
            st = self._feeder.feed(p)
            if t_cap0 is None:
                t_cap0 = p.t
            if self.stream is None:
                if not (st.lh2_sweep and self._matches(st)):
                    continue
                self.stream = st
                self.obj = object_from_config(st.name, st.config, self.frame)
                self.solver = CycleSolver(self.obj, self.stations, self.cfg)
                self._clocks = {}
                for other in self._feeder.cap.devices.values():   # only this device is kept
                    if other is not st:
                        other.lh2_sweep, other.lh2_sync, other.imu = [], [], []
            elif st is not self.stream:
                st.lh2_sweep, st.lh2_sync, st.imu, st.rf_packets = [], [], [], []
                continue
            if t_next is None:
                t_next = p.t + self.cfg.cycle_s
            if p.t < t_next:
                continue
            t_next = p.t + self.cfg.cycle_s
            r = solve_pending(self.solver, take_measurements(self.stream, self.stations, self.obj, self._clocks))
            if r is None:
                continue
            t_host = t_open + (r.t - t_cap0) * scale
            if self.pace > 0:
                wait = t_host - self.clock()
                if wait > 0:
                    self._sleep(wait)
            yield PoseSample(t_host, r.T_world_obj, bool(r.valid), self._device_id(), t_device=r.t)
        self._ended = True
        if self.stream is None:
            raise DeviceError(f"capture {self.path.name}: no device with a config and LH2 sweeps"
                              + (f" matching {self.device!r}" if self.device else ""))

    def _device_id(self) -> str:
        return str(self.stream.config.get("device_serial_number") or self.stream.name)

    def close(self) -> None:
        self._packets = None

    def describe(self) -> dict:
        d = {"kind": self.name, "tracking_frame": self.tracking_frame, "pose_frame": self.frame,
             "capture": str(self.path), "pace": self.pace,
             "base_stations": [{"channel": b.channel, "id": b.id} for b in self.stations]}
        if self.stream is not None:
            d.update(serial=self._device_id(), product=self.stream.name)
        return d
