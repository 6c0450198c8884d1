"""Live USB access to Valve Lighthouse devices with pyusb (no SteamVR).

Finds Valve devices, claims their interfaces (detaching the kernel HID driver), reads the device
config (feature reports 0x10/0x11), switches wired trackers into raw light mode and reads the
interrupt endpoints into a `reports.DeviceStream`, the same handler the capture replay feeds.

RF dongles (0x2101/0x2102): the protocol switch to raw mode 1 (report 0xFF, command 0x87, as
libsurvive sends it and as the shared captures show) is written for Lighthouse 2 and handed to the
stream, which then decodes the v2 payloads (`watchman`). Not verified on hardware here: whether the
dongle answers the config reads without libsurvive's earlier 0xFF commands (0x96 ...). LH1 through
a dongle (raw mode 0) is decoded by the stream (`watchman.decode_lh1_light`) but the live pose source
solves LH2 sweeps only (captures of it are solved offline, `offline.solve_file`).
"""
from __future__ import annotations

import errno as _errno
import time
from dataclasses import dataclass

from scanmap.errors import DeviceError

from .reports import CODENAMES, PRODUCTS, VALVE_VID, DeviceStream

UDEV_RULE = 'SUBSYSTEM=="usb", ATTRS{idVendor}=="28de", MODE="0660", TAG+="uaccess"'
UDEV_HINT = (f"add the udev rule '{UDEV_RULE}' to /etc/udev/rules.d/60-valve-lighthouse.rules, "
             "run 'sudo udevadm control --reload-rules && sudo udevadm trigger' and replug the device")

# interrupt IN endpoints per product (libsurvive driver_vive.c)
ENDPOINTS = {0x2300: (0x81, 0x83, 0x84), 0x2022: (0x81, 0x82, 0x83), 0x2012: (0x81, 0x82, 0x83),
             0x2101: (0x81,), 0x2102: (0x81,), 0x2000: (0x81, 0x82)}
RF_DONGLES = (0x2101, 0x2102)

REQ_GET_REPORT, REQ_SET_REPORT = 0x01, 0x09
REPORT_CHANGE_MODE = 0x04
REPORT_LIGHTCAP_VERBOSITY = 0x07
MODE_RAW_LH1, MODE_RAW_LH2 = 0x00, 0x01
MAX_CONFIG_CHUNKS = 1024


@dataclass
class DeviceInfo:
    product_id: int
    name: str
    codename: str
    serial: str
    bus: int
    address: int


def _usb():
    try:
        import usb.core
        import usb.util
    except ImportError:
        raise DeviceError("pyusb is not installed (pip install pyusb)") from None
    return usb.core, usb.util


def _is_permission(e: Exception) -> bool:
    return getattr(e, "errno", None) in (_errno.EACCES, _errno.EPERM)


def _is_gone(e: Exception) -> bool:
    return getattr(e, "errno", None) in (_errno.ENODEV, _errno.EIO, _errno.ESHUTDOWN)


def _is_timeout(e: Exception, core) -> bool:
    return isinstance(e, getattr(core, "USBTimeoutError", ())) or getattr(e, "errno", None) == _errno.ETIMEDOUT


def find_devices(core=None) -> list:
    """pyusb device objects of every connected Valve device we know (vendor 0x28de)."""
    if core is None:
        core, _ = _usb()
    try:
        devs = list(core.find(find_all=True, idVendor=VALVE_VID) or [])
    except core.NoBackendError:
        raise DeviceError("no libusb backend found (install libusb-1.0-0)") from None
    return [d for d in devs if d.idProduct in ENDPOINTS]


def describe(dev) -> DeviceInfo:
    pid = int(dev.idProduct)
    try:
        serial = dev.serial_number or ""
    except Exception as e:   # pyusb raises ValueError or USBError when it may not read strings
        serial = "(no permission)" if _is_permission(e) or isinstance(e, ValueError) else ""
    return DeviceInfo(pid, PRODUCTS.get(pid, f"0x{pid:04x}"), CODENAMES.get(pid, "UNK"), serial,
                      int(getattr(dev, "bus", 0) or 0), int(getattr(dev, "address", 0) or 0))


class UsbTracker:
    """One open Valve device. `open()` claims and configures it; `poll()` reads reports."""

    def __init__(self, dev, stream: DeviceStream | None = None, core=None, util=None,
                 clock=time.monotonic, lighthouse_gen: int = 2):
        if core is None or util is None:
            core, util = _usb()
        self.dev, self.core, self.util, self.clock = dev, core, util, clock
        self.info = describe(dev)
        self.stream = stream or DeviceStream(product_id=self.info.product_id, name=self.info.codename)
        self.endpoints = ENDPOINTS.get(self.info.product_id, (0x81,))
        self.lighthouse_gen = lighthouse_gen
        self._claimed: list[int] = []
        self._detached: list[int] = []

    # -- setup -----------------------------------------------------------------------------
    def _guard(self, what: str, fn, *a):
        try:
            return fn(*a)
        except self.core.USBError as e:
            if _is_permission(e):
                raise DeviceError(f"no permission to {what} {self.info.name} "
                                  f"(28de:{self.info.product_id:04x}): {UDEV_HINT}") from None
            if _is_gone(e):
                raise DeviceError(f"{self.info.name} disconnected while trying to {what}") from None
            raise DeviceError(f"USB error while trying to {what} {self.info.name}: {e}") from None

    def open(self, read_config: bool = True, raw_mode: bool = True) -> "UsbTracker":
        cfg = self._guard("configure", self.dev.get_active_configuration)
        for intf in cfg:
            i = int(intf.bInterfaceNumber)
            if self._guard("query the kernel driver of", self.dev.is_kernel_driver_active, i):
                self._guard("detach the kernel driver from", self.dev.detach_kernel_driver, i)
                self._detached.append(i)
            self._guard("claim", self.util.claim_interface, self.dev, i)
            self._claimed.append(i)
        if read_config:
            self.read_config()
        if raw_mode and self.info.product_id not in RF_DONGLES:
            self.set_raw_light_mode()
        elif raw_mode and self.lighthouse_gen == 2:
            self.set_rf_raw1_mode()
        return self

    def get_feature(self, report_id: int, length: int = 64) -> bytes:
        data = self._guard(f"read feature report 0x{report_id:02x} of", self.dev.ctrl_transfer,
                           0xA1, REQ_GET_REPORT, 0x0300 | report_id, 0, length, 1000)
        return bytes(data)

    def set_feature(self, payload: bytes) -> None:
        self._guard(f"write feature report 0x{payload[0]:02x} to", self.dev.ctrl_transfer,
                    0x21, REQ_SET_REPORT, 0x0300 | payload[0], 0, payload, 1000)

    def read_config(self) -> dict | None:
        """Feature 0x10 (start/length), then 0x11 chunks until a chunk of size 0."""
        self.stream.handle_feature(self.get_feature(0x10))
        for _ in range(MAX_CONFIG_CHUNKS):
            chunk = self.get_feature(0x11)
            self.stream.handle_feature(chunk)
            if len(chunk) < 2 or chunk[1] == 0 or self.stream.config is not None:
                break
        if self.stream.config is None:
            raise DeviceError(f"{self.info.name}: device config could not be read "
                              f"({'; '.join(self.stream.errors[-1:]) or 'no data'})")
        return self.stream.config

    def set_raw_light_mode(self) -> None:
        mode = MODE_RAW_LH2 if self.lighthouse_gen == 2 else MODE_RAW_LH1
        self.set_feature(bytes([REPORT_CHANGE_MODE, mode, 0, 0, 0]))
        self.set_feature(bytes([REPORT_LIGHTCAP_VERBOSITY, 0x03, 0, 0, 0]))

    def set_rf_raw1_mode(self) -> None:
        """RF dongle: switch the paired device's protocol to raw mode 1 (LH2 words, v2 payloads)."""
        payload = bytes([0xFF, 0x87, 0x06, 0x01, 0x01, 0x00, 0x02, 0x00, 0x00])
        self._guard("write feature report 0xff to", self.dev.ctrl_transfer,
                    0x21, REQ_SET_REPORT, 0x03FF, 0, payload, 1000)
        self.stream.handle_host_write(0x03FF, payload)

    # -- reading -----------------------------------------------------------------------------
    def poll(self, duration_s: float = 0.1, timeout_ms: int = 2) -> int:
        """Read all endpoints round-robin for `duration_s`; returns the number of reports read.

        A disconnect raises DeviceError; everything read so far stays in `self.stream`.
        """
        n = 0
        end = self.clock() + duration_s
        while self.clock() < end:
            for ep in self.endpoints:
                try:
                    data = self.dev.read(ep, 64, timeout_ms)
                except self.core.USBError as e:
                    if _is_timeout(e, self.core):
                        continue
                    if _is_gone(e):
                        raise DeviceError(f"{self.info.name} disconnected after {n} reports") from None
                    if _is_permission(e):
                        raise DeviceError(f"no permission to read {self.info.name}: {UDEV_HINT}") from None
                    self.stream.errors.append(f"read 0x{ep:02x}: {e}")
                    continue
                self.stream.handle_interrupt(self.clock(), ep, bytes(data))
                n += 1
        return n

    def close(self) -> None:
        for i in self._claimed:
            try:
                self.util.release_interface(self.dev, i)
            except Exception:      # closing a vanished device must not mask the original error
                pass
        for i in self._detached:
            try:
                self.dev.attach_kernel_driver(i)
            except Exception:
                pass
        self._claimed, self._detached = [], []

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def open_tracker(serial: str | None = None, core=None, util=None) -> UsbTracker:
    """Open the first known Valve device (or the one whose serial matches)."""
    devs = find_devices(core)
    if not devs:
        raise DeviceError("no Valve Lighthouse device (28de:2300/2022/2101/2102/2012) found on USB")
    for d in devs:
        t = UsbTracker(d, core=core, util=util)
        if serial is None or t.info.serial == serial:
            return t.open()
    raise DeviceError(f"no Valve device with serial {serial!r} (found: "
                      f"{', '.join(describe(d).serial or '?' for d in devs)})")
