"""`scanmap record --reference SERIAL`: a second, static tracker into poses_reference.csv (issue 20),
against the peers the record tests use: the simulated tracker, the DIY receiver over a pty, a capture."""

import numpy as np
import pytest

from devices.ifm.camera import IfmCamera
from devices.ifm.simulator import PcicSimulator, nominal_camera, synthetic_frames
from devices.recorder import Recorder
from devices.trackers.registry import open_pose_source, open_reference_source
from devices.trackers.sim import SimPoseSource
from pty_feed import pty_feeder
from scanmap.cli import main
from scanmap.errors import DeviceError
from scanmap.session import open_session, read_poses_csv


@pytest.fixture(scope="module")
def small_frames():
    return synthetic_frames(nominal_camera(64, 48), n=6)


def test_cli_record_sim_with_reference(tmp_path, capsys):
    rc = main(["record", "--camera", "sim", "--sim-fps", "50", "--tracker", "sim://2?rate=100",
               "--reference", "REF-7", "-o", str(tmp_path / "s"), "--frames", "10"])
    assert rc == 0, capsys.readouterr().err
    s = open_session(tmp_path / "s")
    ref = s.reference_poses
    assert s.meta["reference"]["serial"] == "REF-7" and s.devices["reference"]["serial"] == "REF-7"
    assert ref is not None and abs(len(ref) - len(s.poses)) <= 2 and np.all(np.diff(ref.t) > 0)
    # static within its jitter (no loss of tracking in the first seconds of sim://2)
    assert np.abs(ref.positions - ref.positions.mean(axis=0)).max() < 2e-3
    assert abs(ref.t[0] - s.poses.t[0]) < 0.05
    assert "REF-7" not in s.devices["tracker"]["ids"]


def test_reference_needs_a_tracker(tmp_path, capsys):
    rc = main(["record", "--camera", "sim", "--reference", "X", "-o", str(tmp_path / "s"), "--frames", "2"])
    assert rc != 0 and "--reference needs --tracker" in capsys.readouterr().err


def test_serial_diy_reference_over_a_pty(tmp_path, small_frames):
    """The DIY receiver sends OBJ0 (the camera's) and OBJ1 (the reference) on one port."""
    frames, cam = small_frames

    def line(k):
        return (f"OBJ0\t{10 * k}\t1000\t{0.3 + k * 1e-4:.5f}\t0.2\t1.1\t0.001\t1\t0\t0\t0\n"
                f"OBJ1\t{10 * k + 1}\t1000\t-2.0\t1.5\t1.4\t0.001\t1\t0\t0\t0\n").encode()
    with pty_feeder(line) as port:
        tracker = open_pose_source(f"serial://{port}?format=diy&obj=0")
        assert tracker.set_reference("1")
        with PcicSimulator(frames, cam, fps=50) as sim:
            Recorder(IfmCamera(sim.host, sim.port, timeout=0.5), tmp_path / "s", tracker, frames=15,
                     reference="1").run()
    s = open_session(tmp_path / "s")
    assert len(s.poses) >= 5 and len(s.reference_poses) >= 5
    assert np.allclose(s.reference_poses.positions, [-2.0, 1.5, 1.4]) and np.all(s.poses.positions[:, 0] >= 0.3)
    assert s.devices["tracker"]["ids"] == ["OBJ0"]
    with pytest.raises(DeviceError, match="format=diy"):
        open_pose_source("serial://loop://?format=csv").set_reference("1")


def test_pcap_reference_is_a_second_source(shared_data, tmp_path, capsys):
    """A capture reads one device per source: the reference gets its own (device=SERIAL), read by a
    third reader. The capture holds one tracker, so it is both here: the plumbing, not the physics."""
    cap = shared_data / "lighthouse" / "lh2_test_cal.pcap.gz"
    if not cap.exists():
        pytest.skip("no lighthouse capture")
    url = f"pcap://{cap}?pace=1&device=x"
    assert not open_pose_source(url).set_reference("LHR-1")
    assert open_reference_source(url, "LHR-1").device == "LHR-1"
    with pytest.raises(DeviceError, match="cannot record a reference"):
        open_reference_source("openvr", "LHR-1")
    probe = open_pose_source(f"pcap://{cap}?pace=0")
    probe.open()
    next(iter(probe.samples()))
    serial = probe._device_id()
    out = tmp_path / "s"
    rc = main(["record", "--camera", "sim", "--sim-fps", "25", "--tracker", f"pcap://{cap}?pace=1",
               "--reference", serial, "-o", str(out), "--duration", "2"])
    assert rc == 0, capsys.readouterr().err
    ps, rs = read_poses_csv(out / "poses.csv"), read_poses_csv(out / "poses_reference.csv")
    assert rs.valid.sum() > 25 and abs(len(rs) - len(ps)) < 0.3 * len(ps)
    s = open_session(out)
    assert s.meta["reference"]["serial"] == serial and s.devices["reference"]["kind"] == "lighthouse-pcap"
    assert "gaps" in s.devices["reference"]


class _FakeOpenVR:
    """The part of pyopenvr the OpenVR source calls: two generic trackers, the second a reference."""
    VRApplication_Other, TrackedDeviceClass_GenericTracker, Prop_SerialNumber_String = 4, 3, 1000
    TrackingUniverseStanding, k_unMaxTrackedDeviceCount = 1, 4

    class _Pose:
        def __init__(self, m, valid=True):
            self.mDeviceToAbsoluteTracking, self.bPoseIsValid, self.bDeviceIsConnected = m, valid, True

    class _System:
        serials = {1: "LHR-CAM", 2: "LHR-REF"}

        def getTrackedDeviceClass(self, i):
            return 3 if i in self.serials else 0

        def getStringTrackedDeviceProperty(self, i, prop):
            return self.serials[i]

        def getDeviceToAbsoluteTrackingPose(self, universe, predict, n):
            cam = [[1, 0, 0, 0.5], [0, 1, 0, 1.2], [0, 0, 1, -1.0]]
            ref = [[1, 0, 0, -2.0], [0, 1, 0, 1.5], [0, 0, 1, 0.5]]
            return [None, _FakeOpenVR._Pose(cam), _FakeOpenVR._Pose(ref), None]

    def init(self, kind):
        pass

    def VRSystem(self):
        return self._System()

    def shutdown(self):
        pass


def test_openvr_reference_from_the_same_poll(monkeypatch):
    import sys

    from devices.trackers.openvr import OpenVRPoseSource

    monkeypatch.setitem(sys.modules, "openvr", _FakeOpenVR())
    src = OpenVRPoseSource(rate_hz=1000)          # no serial: the first tracker that is not the reference
    assert src.set_reference("LHR-REF")
    src.open()
    it = src.samples()
    got = [next(it) for _ in range(6)]
    cam = [s for s in got if not s.reference]
    ref = [s for s in got if s.reference]
    assert len(cam) == len(ref) == 3 and {s.device_id for s in cam} == {"LHR-CAM"}
    assert np.allclose(ref[0].T_tracking_tracker[:3, 3], [-2.0, -0.5, 1.5])     # z-up: (x, -z, y)
    bad = OpenVRPoseSource()
    bad.set_reference("LHR-NOPE")
    with pytest.raises(DeviceError, match="reference tracker 'LHR-NOPE' not found"):
        bad.open()
