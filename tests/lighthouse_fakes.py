"""Fake pyusb objects for the Lighthouse USB tests (imported by tests/test_lighthouse_*.py)."""
from __future__ import annotations

import errno
import types

from devices.lighthouse.pcap import iter_usbmon
from devices.lighthouse.gzio import read_gzip_tolerant


class FakeUSBError(Exception):
    def __init__(self, msg, errno=None):
        super().__init__(msg)
        self.errno = errno


class FakeTimeout(FakeUSBError):
    pass


core = types.SimpleNamespace(USBError=FakeUSBError, USBTimeoutError=FakeTimeout, NoBackendError=RuntimeError)


class FakeUtil:
    def __init__(self, deny=False):
        self.deny, self.claimed, self.released = deny, [], []

    def claim_interface(self, dev, i):
        if self.deny:
            raise FakeUSBError("Access denied", errno.EACCES)
        self.claimed.append(i)

    def release_interface(self, dev, i):
        self.released.append(i)


class Intf:
    def __init__(self, n):
        self.bInterfaceNumber = n


class FakeDevice:
    """Answers GET_REPORT 0x10/0x11 from captured responses, interrupt reads from captured reports."""

    def __init__(self, pid, features, reports, unplug_after=None):
        self.idVendor, self.idProduct = 0x28DE, pid
        self.serial_number, self.bus, self.address = "LHR-FAKE0001", 1, 8
        self.features = list(features)
        self.reports = {ep: list(r) for ep, r in reports.items()}
        self.unplug_after = unplug_after
        self.reads = 0
        self.writes = []
        self.kernel = {0: True, 1: True, 2: False}
        self.reattached = []

    def get_active_configuration(self):
        return [Intf(0), Intf(1), Intf(2)]

    def is_kernel_driver_active(self, i):
        return self.kernel[i]

    def detach_kernel_driver(self, i):
        self.kernel[i] = False

    def attach_kernel_driver(self, i):
        self.reattached.append(i)

    def ctrl_transfer(self, rtype, req, wvalue, windex, data_or_len, timeout=None):
        if rtype == 0xA1 and req == 0x01:
            rid = wvalue & 0xFF
            for k, f in enumerate(self.features):
                if f[0] == rid:
                    return bytearray(self.features.pop(k))
            return bytearray([rid, 0])
        self.writes.append((rtype, req, wvalue, bytes(data_or_len)))
        return len(data_or_len)

    def read(self, ep, size, timeout):
        self.reads += 1
        if self.unplug_after is not None and self.reads > self.unplug_after:
            raise FakeUSBError("No such device", errno.ENODEV)
        q = self.reports.get(ep)
        if not q:
            raise FakeTimeout("timeout", errno.ETIMEDOUT)
        return bytearray(q.pop(0))


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        self.t += 0.0001
        return self.t



def captured_reports(path):
    """(feature responses, {endpoint: [reports]}) of a capture, for a FakeDevice."""
    features, reports, submits = [], {}, {}
    for pk in iter_usbmon(read_gzip_tolerant(path)):
        if pk.kind == "S" and pk.xfer == 2:
            submits[pk.urb_id] = pk.setup
        elif pk.kind == "C" and pk.data and pk.status == 0:
            if pk.xfer == 1:
                reports.setdefault(pk.endpoint, []).append(pk.data)
            elif pk.xfer == 2 and submits.get(pk.urb_id, b"")[:2] == b"\xa1\x01":
                features.append(pk.data)
    return features, reports
