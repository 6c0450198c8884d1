"""Pose sources by URL scheme: :data:`BACKENDS` and :func:`open_pose_source`.

* ``serial:///dev/ttyACM0?baud=115200&format=diy|csv`` -> devices.trackers.serial
* ``openvr[://SERIAL]`` -> devices.trackers.openvr (optional ``openvr`` extra)
* ``sim[://SEED][?rate=250&faults=0|1]`` -> devices.trackers.sim
* ``usb[://SERIAL]`` -> devices.lighthouse.source.UsbLighthouseSource
* ``pcap://CAPTURE.pcap.gz[?pace=0&calibration=FILE.json]`` -> devices.lighthouse.source.PcapLighthouseSource
  (a usbmon capture replayed through the live USB decoding and solver).

A new tracker: a :class:`devices.trackers.base.PoseSource` subclass in its own module, and one
factory here. Imports run one way: backends import base, this module imports the backends.
"""
from __future__ import annotations

from typing import Callable
from urllib.parse import parse_qs, urlsplit

from devices.trackers.base import PoseSource
from scanmap.errors import DeviceError


# each factory imports its backend when called: `--tracker sim` need not load the Lighthouse solver
def _serial(url: str) -> PoseSource:
    from devices.trackers.serial import SerialPoseSource

    return SerialPoseSource.from_url(url)


def _openvr(url: str) -> PoseSource:
    from devices.trackers.openvr import OpenVRPoseSource

    return OpenVRPoseSource(serial=urlsplit(url).netloc or None)


def _sim(url: str) -> PoseSource:
    from devices.trackers.sim import SimPoseSource

    q = parse_qs(urlsplit(url).query)
    rate = float(q.get("rate", ["250"])[0])
    seed = int(urlsplit(url).netloc or q.get("seed", ["0"])[0])
    return SimPoseSource(rate_hz=rate, seed=seed, faults=q.get("faults", ["1"])[0] != "0")


def _usb(url: str) -> PoseSource:
    from devices.lighthouse.source import UsbLighthouseSource

    return UsbLighthouseSource(serial=urlsplit(url).netloc or None)


def _pcap(url: str) -> PoseSource:
    from devices.lighthouse.source import PcapLighthouseSource

    return PcapLighthouseSource.from_url(url)


BACKENDS: dict[str, Callable[[str], PoseSource]] = {"serial": _serial, "openvr": _openvr, "sim": _sim, "usb": _usb,
                                                     "pcap": _pcap}


def open_reference_source(url: str, serial: str) -> PoseSource:
    """The source of the static reference tracker `serial` alone, on the backend of the camera
    tracker's `url`, for backends that read one device per source (``PoseSource.set_reference`` False)."""
    scheme = url.split(":", 1)[0] if ":" in url else url
    if scheme == "usb":
        return _usb(f"usb://{serial}")
    if scheme == "pcap":
        path, _, query = url.partition("?")
        keep = [kv for kv in query.split("&") if kv and not kv.startswith("device=")]
        return _pcap(path + "?" + "&".join(keep + [f"device={serial}"]))
    raise DeviceError(f"tracker {url!r} cannot record a reference tracker")


def open_pose_source(url: str) -> PoseSource:
    """Build (not open) the pose source for ``url``; bare ``openvr``/``sim``/``usb`` are accepted."""
    scheme = url.split(":", 1)[0] if ":" in url else url
    if scheme not in BACKENDS:
        raise DeviceError(f"unknown tracker {url!r}; use serial://PORT?baud=..&format=diy|csv, openvr, sim, "
                          "usb[://SERIAL] or pcap://CAPTURE.pcap.gz")
    return BACKENDS[scheme](url if ":" in url else url + "://")
