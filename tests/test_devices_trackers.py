"""Serial pose streams (pseudo-terminals and pyserial loop://), the simulated tracker, OpenVR absence."""
import os
import threading
import time

import numpy as np
import pytest

from devices.trackers.registry import open_pose_source
from devices.trackers.serial import SerialPoseSource, parse_csv_line, parse_diy_line
from devices.trackers.sim import SimPoseSource
from scanmap.errors import DeviceError


def test_parse_diy_lines():
    dev, t, valid, T, has_q = parse_diy_line("OBJ0\t12345\t1000\t0.1\t-0.2\t1.5\t0.001\t1\t0\t0\t0")
    assert (dev, t, valid, has_q) == ("OBJ0", 12.345, True, True)
    assert np.allclose(T[:3, 3], [0.1, -0.2, 1.5]) and np.allclose(T[:3, :3], np.eye(3))
    # 90 deg about z, qw qx qy qz on the wire
    _, _, _, T, _ = parse_diy_line("OBJ1\t1\t800\t0\t0\t0\t0\t0.7071068\t0\t0\t0.7071068")
    assert np.allclose(T[:3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-6)
    assert parse_diy_line("OBJ0\t10\t800\t1\t2\t3\t0.01")[2] is True        # stale fix, still valid
    for fix in (0, 100, 200, 500):
        r = parse_diy_line(f"OBJ0\t10\t{fix}\t1\t2\t3\t0.01")
        assert r[2] is False
    assert parse_diy_line("OBJ0\t10\t0")[2:4] == (False, None)
    for bad in ["", "garbage", "OBJx\t1\t2", "OBJ0\tabc\t1000", "OBJ0\t1\t1000\t1\t2", "OBJ0\t1\t1000\tnan\t0\t0\t0"]:
        assert parse_diy_line(bad) is None, bad


def test_parse_csv_lines():
    t, valid, T = parse_csv_line("1.5,0.1,0.2,0.3,0,0,0,1,1")
    assert t == 1.5 and valid and np.allclose(T[:3, 3], [0.1, 0.2, 0.3])
    assert parse_csv_line("1.5,0.1,0.2,0.3,0,0,0,1,0")[1] is False
    for bad in ["1,2,3", "a,0,0,0,0,0,0,1,1", "1,0,0,0,0,0,0,0,1", "1,nan,0,0,0,0,0,1,1"]:
        assert parse_csv_line(bad) is None, bad


def test_url_parsing():
    s = open_pose_source("serial:///dev/ttyACM0?baud=9600&format=csv")
    assert (s.port, s.baud, s.fmt) == ("/dev/ttyACM0", 9600, "csv")
    s = open_pose_source("serial://loop://?format=diy&obj=any")
    assert s.port == "loop://" and s.obj is None
    with pytest.raises(DeviceError, match="diy or csv"):
        open_pose_source("serial:///dev/x?format=xml")
    with pytest.raises(DeviceError, match="unknown tracker"):
        open_pose_source("bluetooth://x")
    assert isinstance(open_pose_source("sim"), SimPoseSource)


def test_loop_url_csv_with_garbage_and_partial_lines():
    src = SerialPoseSource("loop://", fmt="csv", timeout=0.05).open()
    ser = src._ser
    ser.write(b"t,tx,ty,tz,qx,qy,qz,qw,valid\n0.0,1,2,3,0,0,0,1,1\n\xff\xfe garbage\nnot,a,pose\n")
    ser.write(b"0.1,1,2,3,0,0,0,1,0\n0.2,1,2")        # partial line: completed below
    it = src.samples()
    a, b = next(it), next(it)
    ser.write(b",3,0,0,0,1,1\n")
    c = next(it)
    assert [x.t_device for x in (a, b, c)] == [0.0, 0.1, 0.2]
    assert [x.valid for x in (a, b, c)] == [True, False, True]
    assert src.bad_lines == 2
    # an overlong line is dropped, not buffered (loop:// holds 4 KiB: write from another thread)
    threading.Thread(target=ser.write, args=(b"x" * 5000 + b"\n0.3,1,2,3,0,0,0,1,1\n",), daemon=True).start()
    assert next(it).t_device == 0.3
    src.close()


def test_pty_diy_stream_and_port_that_disappears():
    master, slave = os.openpty()
    name = os.ttyname(slave)
    src = SerialPoseSource(name, fmt="diy", obj=0, timeout=0.05, stale_after=0.5).open()
    lines = [b"OBJ0\t100\t1000\t0.1\t0.2\t0.3\t0.001\t1\t0\t0\t0\r\n",
             b"OBJ1\t100\t1000\t9\t9\t9\t0.001\r\n",          # another object: filtered
             b"#boot banner\r\n",
             b"OBJ0\t133\t500\t0.1\t0.2\t0.3\t0.002\r\n",     # fix 500: invalid
             b"OBJ0\t166\t800\t0.11\t0.2\t0.3\t0.002\r\n"]

    def writer():
        for ln in lines:
            os.write(master, ln[:5])
            time.sleep(0.01)
            os.write(master, ln[5:])
    threading.Thread(target=writer, daemon=True).start()
    it = src.samples()
    got = [next(it) for _ in range(3)]
    assert [g.valid for g in got] == [True, False, True]
    assert [g.device_id for g in got] == ["OBJ0"] * 3
    assert np.allclose(got[2].T_tracking_tracker[:3, 3], [0.11, 0.2, 0.3])
    assert src.bad_lines == 1
    os.close(master)                       # the device goes away
    t0 = time.monotonic()
    with pytest.raises(DeviceError):
        next(it)
    assert time.monotonic() - t0 < 2.0
    src.close()
    os.close(slave)


def test_missing_port_is_device_error():
    with pytest.raises(DeviceError, match="cannot open serial tracker"):
        SerialPoseSource("/dev/does-not-exist-5").open()


def test_sim_tracker_rate_and_faults():
    src = SimPoseSource(rate_hz=250, seed=3).open()
    it = src.samples()
    t0 = time.monotonic()
    s = [next(it) for _ in range(125)]
    el = time.monotonic() - t0
    assert 0.4 < el < 1.0                       # paced in real time: 125 samples at 250 Hz = 0.5 s
    t_host = np.array([x.t_host for x in s])
    assert np.all(np.diff(t_host) >= 0)
    # fault model over a long stretch (not paced): jumps and holds happen
    fm = src.fault_model
    from devices.trackers.sim import true_path

    t = np.arange(0, 120, 1 / 250)
    T, valid = fm.apply(t, true_path(t))
    step = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1)
    assert (step > 0.008).any()                  # a jump: true motion is ~1 mm per sample
    assert (step == 0).any()                     # held (frozen or lost) poses
    assert (~valid).any()


def test_openvr_missing_runtime_is_clear():
    from devices.trackers.openvr import OpenVRPoseSource

    with pytest.raises(DeviceError, match="openvr"):
        OpenVRPoseSource().open()


def test_openvr_y_up_to_z_up():
    from devices.trackers.openvr import openvr_matrix_to_T

    # tracker 1.7 m up (OpenVR +y), 2 m in front (OpenVR -z), yawed 90 deg about OpenVR's y (up)
    m = [[0, 0, 1, 0.5], [0, 1, 0, 1.7], [-1, 0, 0, -2.0]]
    T = openvr_matrix_to_T(m)
    assert np.allclose(T[:3, 3], [0.5, 2.0, 1.7])
    assert np.isclose(np.linalg.det(T[:3, :3]), 1.0)
    # a rotation about OpenVR's up axis is a rotation about z in the z-up frame: z stays fixed
    up_in_tracker = np.linalg.inv(T[:3, :3]) @ [0, 0, 1]
    assert np.allclose(up_in_tracker, [0, 1, 0])


def test_burst_of_lines_gets_increasing_host_stamps():
    src = SerialPoseSource("loop://", fmt="csv", timeout=0.05).open()
    src._ser.write(b"".join(b"%.3f,0,0,0,0,0,0,1,1\n" % (k * 0.004) for k in range(20)))
    time.sleep(0.05)
    it = src.samples()
    got = [next(it) for _ in range(20)]
    t = np.array([g.t_host for g in got])
    assert np.all(np.diff(t) > 0)
    # back-dated by the device clock: 4 ms apart like the device says
    assert np.allclose(np.diff(t), 0.004, atol=1e-4)
    src.close()
