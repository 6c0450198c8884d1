"""Live USB logic with a fake pyusb device that replays the reports of a real capture."""
from __future__ import annotations

import errno
import types

import pytest

from devices.lighthouse import usb as lusb
from devices.lighthouse.gzio import read_gzip_tolerant
from devices.lighthouse.pcap import iter_usbmon, replay_pcap
from scanmap.errors import DeviceError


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


@pytest.fixture(scope="module")
def captured(shared_data):
    p = shared_data / "lighthouse" / "tracker-gen2-wired-buttons.pcap.gz"
    if not p.exists():
        pytest.skip("no capture")
    raw = read_gzip_tolerant(p)
    features, reports, submits = [], {}, {}
    for pk in iter_usbmon(raw):
        if pk.kind == "S" and pk.xfer == 2:
            submits[pk.urb_id] = pk.setup
        elif pk.kind == "C" and pk.data and pk.status == 0:
            if pk.xfer == 1:
                reports.setdefault(pk.endpoint, []).append(pk.data)
            elif pk.xfer == 2 and submits.get(pk.urb_id, b"")[:2] == b"\xa1\x01":
                features.append(pk.data)
    return p, features, reports


def test_open_reads_config_and_sets_raw_mode(captured):
    p, features, reports = captured
    dev, util = FakeDevice(0x2300, features, reports), FakeUtil()
    t = lusb.UsbTracker(dev, core=core, util=util, clock=Clock()).open()
    assert util.claimed == [0, 1, 2] and t._detached == [0, 1]
    assert t.stream.config["device_serial_number"] == replay_pcap(p).devices[(1, 12)].config["device_serial_number"]
    assert [w[3][:2] for w in dev.writes] == [b"\x04\x01", b"\x07\x03"]
    assert all(w[:3] == (0x21, 0x09, 0x0300 | w[3][0]) for w in dev.writes)
    t.close()
    assert util.released == [0, 1, 2] and dev.reattached == [0, 1]


def test_poll_feeds_the_same_decoder_as_replay(captured):
    p, features, reports = captured
    dev = FakeDevice(0x2300, features, reports)
    t = lusb.UsbTracker(dev, core=core, util=FakeUtil(), clock=Clock()).open()
    n = t.poll(duration_s=10.0)
    assert n == sum(len(v) for v in reports.values())
    ref = replay_pcap(p).devices[(1, 12)]
    assert len(t.stream.imu) == len(ref.imu) > 1000
    assert len(t.stream.lh2_sweep) == len(ref.lh2_sweep) and t.stream.errors == []


def test_permission_error_names_the_udev_rule(captured):
    p, features, reports = captured
    t = lusb.UsbTracker(FakeDevice(0x2300, features, reports), core=core, util=FakeUtil(deny=True), clock=Clock())
    with pytest.raises(DeviceError, match="udev rule.*28de"):
        t.open()


def test_disconnect_keeps_data(captured):
    p, features, reports = captured
    dev = FakeDevice(0x2300, features, reports, unplug_after=300)
    t = lusb.UsbTracker(dev, core=core, util=FakeUtil(), clock=Clock()).open()
    with pytest.raises(DeviceError, match="disconnected"):
        t.poll(duration_s=10.0)
    assert len(t.stream.imu) > 50


def test_find_and_open_by_serial(captured):
    p, features, reports = captured
    dev = FakeDevice(0x2300, features, reports)
    other = types.SimpleNamespace(idVendor=0x28DE, idProduct=0x1234)
    fcore = types.SimpleNamespace(**vars(core), find=lambda find_all, idVendor: [other, dev])
    assert lusb.find_devices(fcore) == [dev]
    t = lusb.open_tracker("LHR-FAKE0001", core=fcore, util=FakeUtil())
    assert t.info.codename == "T20" and t.stream.config is not None
    with pytest.raises(DeviceError, match="serial"):
        lusb.open_tracker("LHR-NOPE", core=fcore, util=FakeUtil())
    empty = types.SimpleNamespace(**vars(core), find=lambda find_all, idVendor: [])
    with pytest.raises(DeviceError, match="no Valve"):
        lusb.open_tracker(core=empty, util=FakeUtil())
