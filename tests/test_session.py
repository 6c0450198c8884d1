import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from scanmap import geometry
from scanmap.camera import CameraModel
from scanmap.cli import main
from scanmap.errors import SessionError
from scanmap.session import PoseStream, SessionWriter, open_session, read_poses_csv, write_poses_csv

CAM = CameraModel(32, 24, 30.0, 30.0, 15.5, 11.5, depth="radial", depth_scale=0.001)
T_TRACKER_CAMERA = geometry.make_T(np.eye(3), [0.03, -0.01, 0.05])


def _write_session(path: Path, n_frames=5, rate=250.0, duration=1.2) -> Path:
    rng = np.random.default_rng(0)
    with SessionWriter(path, CAM, T_TRACKER_CAMERA, "lighthouse", devices={"camera": {"kind": "test"}}) as w:
        t = np.arange(0, duration, 1 / rate)
        T = geometry.make_T(np.eye(3)[None].repeat(len(t), 0), np.column_stack([t * 0.3, np.zeros_like(t), np.ones_like(t)]))
        w.add_poses(t, T, np.ones(len(t), bool))
        for i in range(n_frames):
            depth = rng.integers(500, 3000, (24, 32)).astype(np.uint16)
            depth[0, 0] = 0
            amp = rng.integers(0, 4000, (24, 32)).astype(np.uint16)
            conf = np.zeros((24, 32), np.uint8)
            conf[1, 1] = 1
            w.add_frame(0.1 + 0.2 * i, depth, amp, conf)
    return path


def test_round_trip(tmp_path):
    s = open_session(_write_session(tmp_path / "s"))
    assert len(s.frames) == 5 and s.kind == "scanmap"
    assert np.allclose(s.T_tracker_camera, T_TRACKER_CAMERA)
    f = s.load_frame(2)
    assert f.depth_m.dtype == np.float32 and f.amplitude.dtype == np.uint16
    assert not f.valid[0, 0] and not f.valid[1, 1] and f.valid[2, 2]
    t, T_tracking_camera, ok = s.camera_poses_prior()
    assert ok.all()
    # frame at t = 0.5 s: tracker at x = 0.15 m, camera offset by T_tracker_camera
    assert np.allclose(T_tracking_camera[2, :3, 3], [0.15 + 0.03, -0.01, 1.05], atol=1e-5)


def test_pose_stream_validity_gaps():
    t = np.array([0.0, 0.01, 0.02, 0.5, 0.51])
    T = np.repeat(np.eye(4)[None], 5, 0)
    s = PoseStream(t, T, np.array([1, 1, 0, 1, 1], bool))
    _, ok = s.at(np.array([0.005, 0.015, 0.3, 0.505, 0.6, 5.0]))
    # 0.015 s lies in a 0.49 s gap of valid samples: no trustworthy pose even near the last good one
    assert ok.tolist() == [True, False, False, True, True, False]


def test_tolerant_reader(tmp_path, caplog):
    p = _write_session(tmp_path / "s")
    # a truncated last line, a NaN pose, a row of garbage
    with open(p / "poses.csv", "a") as f:
        f.write("1.5,nan,0,0,0,0,0,1,1\nhello\n1.6,0.1,0.2")
    with open(p / "frames.csv", "a") as f:
        f.write("5,1.1,depth/000005.png,,\n6,1.3,depth/0000")
    (p / "depth" / "000003.png").unlink()
    s = open_session(p)
    assert [f.index for f in s.frames] == [0, 1, 2, 4]
    assert len(s.poses) == 300
    text = caplog.text
    assert "truncated" in text and "missing" in text and "NaN" in text


def test_corrupt_frame_is_skipped_when_iterating(tmp_path, caplog):
    p = _write_session(tmp_path / "s")
    (p / "depth" / "000001.png").write_bytes(b"\x89PNG broken")
    s = open_session(p)
    frames = list(s.iter_frames())
    assert [f.index for f in frames] == [0, 2, 3, 4]
    assert "frame 1" in caplog.text or "000001" in caplog.text
    with pytest.raises(SessionError):
        s.load_frame(1)
    with pytest.raises(SessionError, match="no frame 99"):
        s.load_frame(99)


@pytest.mark.parametrize("change, message", [
    (lambda p: (p / "session.json").unlink(), "no session.json"),
    (lambda p: _edit_json(p, format="something-else"), "format"),
    (lambda p: _edit_json(p, version=2), "version 2"),
    (lambda p: (p / "session.json").write_text("{not json"), "not valid JSON"),
    (lambda p: _edit_json(p, T_tracker_camera=[[1, 0], [0, 1]]), "T_tracker_camera"),
    (lambda p: (p / "frames.csv").write_text("index,t,depth,amplitude,confidence\n"), "no usable frames"),
    (lambda p: (p / "frames.csv").write_text("wrong,header\n"), "header"),
])
def test_unusable_sessions_fail_with_one_line(tmp_path, capsys, change, message):
    p = _write_session(tmp_path / "s")
    change(p)
    with pytest.raises(SessionError, match=message):
        open_session(p)
    rc = main(["info", str(p)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert err[-1].startswith("error: ") and message in err[-1]
    assert "Traceback" not in "\n".join(err)


def _edit_json(p, **fields):
    meta = json.loads((p / "session.json").read_text())
    meta.update(fields)
    (p / "session.json").write_text(json.dumps(meta))


def test_readers_ignore_unknown_fields(tmp_path):
    p = _write_session(tmp_path / "s")
    _edit_json(p, future_field={"a": 1}, camera={**CAM.to_dict(), "serial": "X"})
    assert open_session(p).meta["future_field"] == {"a": 1}


def test_info_command(tmp_path, capsys):
    p = _write_session(tmp_path / "s")
    assert main(["info", str(p)]) == 0
    out = capsys.readouterr().out
    assert "5 over 0.8 s" in out and "250.0 Hz" in out and "100.0 % valid" in out
    assert main(["info", str(tmp_path / "nothing")]) == 2


def test_info_reports_tracker_faults(tmp_path, capsys):
    p = _write_session(tmp_path / "s")
    s = read_poses_csv(p / "poses.csv")
    T = s.T_tracking_tracker.copy()
    # a Lighthouse's optical poses carry jitter (0.1-1 mm); a jitter-free stream reads as IMU-only
    T[:, :3, 3] += np.random.default_rng(1).normal(0, 0.0003, (len(T), 3))
    T[100:150] = T[100]              # frozen for 0.2 s
    T[180:200, 1, 3] += 0.015        # a 15 mm jump for 80 ms
    valid = s.valid.copy()
    valid[250:260] = False           # a loss of tracking
    write_poses_csv(p / "poses.csv", PoseStream(s.t, T, valid))
    assert main(["info", str(p)]) == 0
    out = capsys.readouterr().out
    assert "1 loss" in out and "1 frozen" in out and "1 jump" in out, out


def test_writer_refuses_to_overwrite(tmp_path):
    p = _write_session(tmp_path / "s")
    with pytest.raises(SessionError, match="already holds"):
        SessionWriter(p, CAM)


def test_writer_append_resumes_indices(tmp_path):
    p = _write_session(tmp_path / "s")
    with SessionWriter(p, CAM, append=True) as w:
        assert w.add_frame(2.0, np.full((24, 32), 1000, np.uint16)) == 5
    assert len(open_session(p).frames) == 6


RECORDER = textwrap.dedent("""
    import sys, time
    import numpy as np
    from scanmap.camera import CameraModel
    from scanmap.session import SessionWriter
    cam = CameraModel(32, 24, 30.0, 30.0, 15.5, 11.5)
    w = SessionWriter(sys.argv[1], cam)
    t0 = time.monotonic()
    i = 0
    while True:
        t = time.monotonic() - t0
        w.add_pose(t, np.eye(4), True)
        if i % 10 == 0:
            w.add_frame(t, np.full((24, 32), 1000 + i % 500, np.uint16), np.zeros((24, 32), np.uint16))
        i += 1
        time.sleep(0.004)
""")


@pytest.mark.parametrize("delay", [0.6, 1.3, 2.1])
def test_kill_minus_9_leaves_a_loadable_session(tmp_path, delay):
    script = tmp_path / "rec.py"
    script.write_text(RECORDER)
    out = tmp_path / "s"
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    proc = subprocess.Popen([sys.executable, str(script), str(out)], env=env)
    # wait until the writer has started, then kill it at a moment unrelated to its flushes
    t_end = time.monotonic() + 30
    while not (out / "poses.csv").exists() and time.monotonic() < t_end:
        time.sleep(0.05)
    started = time.monotonic()
    time.sleep(delay)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    alive = time.monotonic() - started
    s = open_session(out)
    assert len(s.frames) >= 1
    # at most one second lost: the recorded stream reaches to within 1 s of the kill
    assert s.poses.t[-1] > alive - 1.0 - 0.3
    for f in s.iter_frames():
        assert f.depth_m.shape == (24, 32)
