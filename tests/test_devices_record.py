"""Recorder and `scanmap record` in-process: reconnects, gaps, latency, bad inputs, serial over a pty."""
import time

import numpy as np
import pytest

from devices.ifm.camera import IfmCamera
from devices.ifm.simulator import PcicSimulator, nominal_camera, synthetic_frames
from devices.recorder import Recorder, TrackerMonitor
from devices.trackers.sim import SimPoseSource
from pty_feed import pty_feeder
from scanmap.cli import main
from scanmap.session import open_session



@pytest.fixture(scope="module")
def small_frames():
    return synthetic_frames(nominal_camera(64, 48), n=6)


def test_record_with_camera_disconnect_records_gap(tmp_path, small_frames):
    frames, cam = small_frames
    with PcicSimulator(frames, cam, fps=50, disconnect_after=10) as sim:
        summary = Recorder(IfmCamera(sim.host, sim.port, timeout=0.5), tmp_path / "s",
                           SimPoseSource(rate_hz=200, seed=1), frames=25).run()
    assert summary.frames == 25
    assert sim.connections >= 3
    s = open_session(tmp_path / "s")
    assert len(s.frames) == 25 and len(s.poses.t) > 10
    gaps = s.devices["camera"]["gaps"]
    assert gaps and all(g["t_end"] >= g["t_start"] for g in gaps)
    assert s.devices["tracker"]["gaps"] == []
    assert s.meta["recording"]["complete"] is True
    assert s.devices["camera"]["latency_s"] == 0.0
    assert s.devices["camera"]["latency"]["delivery_delay_s"] >= 0
    assert s.devices["tracker"]["latency"]["samples"] > 0 and s.devices["tracker"]["ids"] == ["sim-1"]
    # frames keep their host-time order across reconnects
    t = np.array([f.t for f in s.frames])
    assert np.all(np.diff(t) > 0)


def test_record_stalled_camera_reconnects(tmp_path, small_frames):
    frames, cam = small_frames
    with PcicSimulator(frames, cam, fps=50, stall_after=5) as sim:
        summary = Recorder(IfmCamera(sim.host, sim.port, timeout=0.3), tmp_path / "s", frames=12).run()
    assert summary.frames == 12 and any("stalled" in g["error"] or "slow" in g["error"] for g in summary.gaps)


def test_no_camera_is_clear_error(tmp_path):
    import socket

    from scanmap.errors import DeviceError

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    with pytest.raises(DeviceError, match="no camera frame"):
        Recorder(IfmCamera("127.0.0.1", port, timeout=0.2), tmp_path / "s", frames=1, first_frame_timeout=1.0).run()
    assert not (tmp_path / "s" / "frames.csv").exists()


def test_tracker_monitor_flags_frozen_and_jumps():
    m = TrackerMonitor()
    T = np.eye(4)
    for i in range(100):                     # frozen: identical valid poses for 0.4 s
        m.add(i * 0.004, T, True)
    assert "tracker FROZEN (identical poses)" in m.warnings(0.4)
    T2 = np.eye(4)
    T2[0, 3] = 0.02                          # 20 mm in 4 ms
    m.add(0.400, T2, True)
    assert m.jumps == 1 and "tracker JUMPING" in m.warnings(0.5)


def test_cli_record_sim(tmp_path, capsys):
    rc = main(["record", "--camera", "sim", "--sim-fps", "50", "--tracker", "sim://2?rate=100",
               "-o", str(tmp_path / "s"), "--frames", "10"])
    assert rc == 0
    assert main(["info", str(tmp_path / "s")]) == 0
    err = capsys.readouterr().err
    assert "recorded 10 frames" in err


def test_cli_record_bad_inputs(tmp_path, capsys):
    bad = tmp_path / "T.json"
    bad.write_text("[[1,2],[3,4]]")
    assert main(["record", "--camera", "sim", "-o", str(tmp_path / "x"), "--T-tracker-camera", str(bad)]) == 2
    assert main(["record", "--camera", "tcp://nowhere", "-o", str(tmp_path / "y")]) == 2
    assert main(["record", "--camera", "sim", "--tracker", "carrier-pigeon", "-o", str(tmp_path / "z")]) == 2
    err = capsys.readouterr().err
    assert "expected a finite 4x4" in err and "ifm://HOST" in err and "unknown tracker" in err
    assert "Traceback" not in err


def test_missing_tracker_backend_fails_fast(tmp_path, small_frames, capsys):
    frames, cam = small_frames
    with PcicSimulator(frames, cam, fps=50) as sim:
        t0 = time.monotonic()
        rc = main(["record", "--camera", f"ifm://127.0.0.1:{sim.port}", "--no-xmlrpc", "--tracker", "openvr",
                   "-o", str(tmp_path / "s"), "--frames", "5"])
    assert rc == 2 and time.monotonic() - t0 < 8
    assert "pip install scanmap[openvr]" in capsys.readouterr().err


def test_cli_record_ifm_without_xmlrpc_and_serial_tracker_over_pty(tmp_path, small_frames, capsys):
    """ifm:// with an unreachable XML-RPC port still records (warning); poses come over a pty."""
    import socket

    frames, cam = small_frames
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    dead = s.getsockname()[1]
    s.close()
    with pty_feeder(lambda k: f"{k * 0.01:.3f},0.1,0.2,{0.3 + k * 1e-4:.5f},0,0,0,1,1\n".encode()) as port, \
            PcicSimulator(frames, cam, fps=50) as sim:
        rc = main(["record", "--camera", f"ifm://127.0.0.1:{sim.port}", "--xmlrpc-port", str(dead),
                   "--frame-rate", "25", "--tracker", f"serial://{port}?format=csv",
                   "-o", str(tmp_path / "s"), "--frames", "15"])
    assert rc == 0
    err = capsys.readouterr().err
    assert "recording from PCIC alone" in err
    ses = open_session(tmp_path / "s")
    assert len(ses.frames) == 15 and len(ses.poses.t) >= 5 and ses.poses.valid.all()
    assert ses.devices["tracker"]["format"] == "csv"
    assert "error" in ses.devices["camera"]["config"]


def test_tracker_that_disappears_leaves_a_recorded_gap(tmp_path, small_frames):
    from devices.trackers.serial import SerialPoseSource

    frames, cam = small_frames
    # 0.4 s of poses, then the bridge dies
    with pty_feeder(lambda k: f"{k * 0.01:.3f},0,0,0,0,0,0,1,1\n".encode(), count=40) as port, \
            PcicSimulator(frames, cam, fps=50) as sim:
        summary = Recorder(IfmCamera(sim.host, sim.port), tmp_path / "s",
                           SerialPoseSource(port, fmt="csv", timeout=0.05, stale_after=0.3), frames=60).run()
    s = open_session(tmp_path / "s")
    gaps = s.devices["tracker"]["gaps"]
    assert summary.frames == 60 and gaps and gaps[0]["t_end"] is not None
    assert s.poses.t[-1] <= gaps[0]["t_start"] + 0.05       # no poses were invented during the gap
    assert s.meta["recording"]["complete"] is True
