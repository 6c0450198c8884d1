"""Pose sources: one interface for every tracker backend (serial, OpenVR, simulated, USB Lighthouse).

A backend is a :class:`PoseSource`: ``open()``, then ``samples()`` yields :class:`PoseSample`
stamped on the host monotonic clock, ``close()``. Backends raise :class:`scanmap.errors.DeviceError`
when the device is gone; the recorder reconnects with backoff (it calls ``close()`` then ``open()``).

This module is the interface only; backends import it, and :mod:`devices.trackers.registry` maps
URL schemes onto the backends (``open_pose_source(url)``), so imports run one way.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Iterator

import numpy as np

from scanmap.errors import DeviceError


class BackendMissing(DeviceError):
    """The backend cannot work in this installation (missing package or module): retrying is useless."""


@dataclass
class PoseSample:
    t_host: float                 # host monotonic clock, seconds
    T_tracking_tracker: np.ndarray  # (4, 4)
    valid: bool
    device_id: str
    t_device: float | None = None  # the device's own clock (s) when it sends one
    reference: bool = False        # a sample of the static reference tracker (``record --reference``)


class PoseSource:
    """Base class; subclasses implement ``open``, ``samples`` and ``close``."""

    name = "tracker"
    tracking_frame = "lighthouse"    # written to session.json
    nominal_latency_s = 0.0          # device-side delay before the host sees a sample, if known
    reference: str | None = None     # serial of a static reference tracker this source also yields

    def set_reference(self, serial: str) -> bool:
        """Also yield the samples of the reference tracker `serial` (``PoseSample.reference`` True).
        False: this backend reads one device per source (the recorder opens a second one for it)."""
        return False

    def __init__(self, clock=time.monotonic):
        self.clock = clock

    def open(self) -> "PoseSource":
        return self

    def samples(self) -> Iterator[PoseSample]:   # pragma: no cover - interface
        raise NotImplementedError

    def close(self) -> None:
        pass

    def describe(self) -> dict:
        """What goes into session.json ``devices``."""
        return {"kind": self.name, "tracking_frame": self.tracking_frame}

    def __enter__(self):
        return self.open()

    def __exit__(self, *exc):
        self.close()
