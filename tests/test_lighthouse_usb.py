"""Live USB logic with a fake pyusb device that replays the reports of a real capture."""
from __future__ import annotations

import types

import pytest

from devices.lighthouse import usb as lusb
from devices.lighthouse.pcap import replay_pcap
from scanmap.errors import DeviceError
from lighthouse_fakes import Clock, FakeDevice, FakeUtil, captured_reports, core


@pytest.fixture(scope="module")
def captured(shared_data):
    p = shared_data / "lighthouse" / "tracker-gen2-wired-buttons.pcap.gz"
    if not p.exists():
        pytest.skip("no capture")
    features, reports = captured_reports(p)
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


def test_usb_pose_source_solves_live(shared_data):
    """`--tracker usb://` path: fake device replaying lh2_test_cal's reports -> valid poses."""
    import numpy as np

    from devices.trackers.registry import open_pose_source
    p = shared_data / "lighthouse" / "lh2_test_cal.pcap.gz"
    features, reports = captured_reports(p)
    src = open_pose_source("usb://LHR-FAKE0001")
    assert type(src).__name__ == "UsbLighthouseSource" and src.serial == "LHR-FAKE0001"
    src.calibration = str(p) + ".json"
    src._opener = lambda serial: lusb.UsbTracker(FakeDevice(0x2300, features, reports), core=core,
                                                 util=FakeUtil(), clock=Clock()).open()
    got = []
    with src:
        with pytest.raises(DeviceError, match="no reports"):     # the fake runs dry: device silent
            for s in src.samples():
                got.append(s)
    valid = [s for s in got if s.valid]
    assert len(valid) > 25 and valid[0].device_id == "LHR-FAKE0001"
    pos = np.array([s.T_tracking_tracker[:3, 3] for s in valid])
    assert np.all(np.linalg.norm(pos - np.median(pos, axis=0), axis=1) < 0.05)
    assert src.describe()["kind"] == "lighthouse-usb"


def test_usb_pose_source_needs_calibration(tmp_path, monkeypatch):
    from devices.lighthouse.source import UsbLighthouseSource
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.delenv("SCANMAP_LIGHTHOUSE_CALIBRATION", raising=False)
    monkeypatch.chdir(tmp_path)
    with pytest.raises(DeviceError, match="calibration"):
        UsbLighthouseSource().open()
