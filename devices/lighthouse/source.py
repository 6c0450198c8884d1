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
from scanmap.errors import DeviceError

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
        return self

    def _take(self):
        st = self.tracker.stream
        m = measurements_from_stream(st, self.stations, self.obj)
        # consumed sweeps go; a few syncs stay to anchor the next sweeps; the IMU list is bounded
        st.lh2_sweep = []
        st.lh2_sync = st.lh2_sync[-_KEEP_SYNCS:]
        st.imu = st.imu[-2000:]
        return m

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
            t, lh, s, ax, ang = self.solver.filter(*self._take())
            if len(t) == 0:
                continue
            r = self.solver.solve(t, lh, s, ax, ang)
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
