"""Pose sources: one interface for every tracker backend (serial, OpenVR, simulated, USB Lighthouse).

A backend is a :class:`PoseSource`: ``open()``, then ``samples()`` yields :class:`PoseSample`
stamped on the host monotonic clock, ``close()``. Backends raise :class:`scanmap.errors.DeviceError`
when the device is gone; the recorder reconnects with backoff (it calls ``close()`` then ``open()``).

Backends are looked up by URL scheme in :data:`BACKENDS` (:func:`open_pose_source`):

* ``serial:///dev/ttyACM0?baud=115200&format=diy|csv`` -> devices.trackers.serial
* ``openvr[://SERIAL]`` -> devices.trackers.openvr (optional ``openvr`` extra)
* ``sim[://SEED]`` -> devices.trackers.sim
* ``usb[://SERIAL]`` -> devices.lighthouse (written in its own issue; it provides a PoseSource
  subclass named ``UsbLighthouseSource`` taking ``(serial: str | None)``).
* ``pcap://CAPTURE.pcap.gz[?pace=0&calibration=FILE.json]`` -> devices.lighthouse.PcapLighthouseSource
  (a usbmon capture replayed through the live USB decoding and solver).
"""
from __future__ import annotations

import importlib
import time
from dataclasses import dataclass
from typing import Iterator
from urllib.parse import parse_qs, urlsplit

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


class PoseSource:
    """Base class; subclasses implement ``open``, ``samples`` and ``close``."""

    name = "tracker"
    tracking_frame = "lighthouse"    # written to session.json
    nominal_latency_s = 0.0          # device-side delay before the host sees a sample, if known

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


def _serial(url):
    from devices.trackers.serial import SerialPoseSource

    return SerialPoseSource.from_url(url)


def _openvr(url):
    from devices.trackers.openvr import OpenVRPoseSource

    return OpenVRPoseSource(serial=urlsplit(url).netloc or None)


def _sim(url):
    from devices.trackers.sim import SimPoseSource

    q = parse_qs(urlsplit(url).query)
    rate = float(q.get("rate", ["250"])[0])
    seed = int(urlsplit(url).netloc or q.get("seed", ["0"])[0])
    return SimPoseSource(rate_hz=rate, seed=seed, faults=q.get("faults", ["1"])[0] != "0")


def _usb(url):
    try:
        mod = importlib.import_module("devices.lighthouse")
        cls = getattr(mod, "UsbLighthouseSource")
    except (ImportError, AttributeError):
        raise BackendMissing("the USB Lighthouse backend (devices.lighthouse.UsbLighthouseSource) is not "
                          "available in this build; use --tracker serial://... or openvr") from None
    return cls(serial=urlsplit(url).netloc or None)


def _pcap(url):
    try:
        cls = getattr(importlib.import_module("devices.lighthouse"), "PcapLighthouseSource")
    except (ImportError, AttributeError):
        raise BackendMissing("the Lighthouse capture replay (devices.lighthouse.PcapLighthouseSource) is not "
                             "available in this build") from None
    return cls.from_url(url)


BACKENDS = {"serial": _serial, "openvr": _openvr, "sim": _sim, "usb": _usb, "pcap": _pcap}


def open_pose_source(url: str) -> PoseSource:
    """Build (not open) the pose source for ``url``; bare ``openvr``/``sim``/``usb`` are accepted."""
    scheme = url.split(":", 1)[0] if ":" in url else url
    if scheme not in BACKENDS:
        raise DeviceError(f"unknown tracker {url!r}; use serial://PORT?baud=..&format=diy|csv, openvr, sim, usb[://SERIAL] or pcap://CAPTURE.pcap.gz")
    return BACKENDS[scheme](url if ":" in url else url + "://")
