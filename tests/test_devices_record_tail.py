"""The recorder's last rows: what the readers queued when the sources died is written through the
same path as the main loop (strictly increasing pose times, latency, live monitor, device ids)."""
import threading
import time

import numpy as np

from devices.ifm.camera import CameraFrame
from devices.ifm.simulator import nominal_camera
from devices.recorder import Recorder
from devices.trackers.base import PoseSample, PoseSource
from scanmap.errors import DeviceError
from scanmap.session import open_session

CAM = nominal_camera(16, 12)


class _Dying:
    """A source that streams until `burst` is set, then queues a final burst at once and dies."""

    def __init__(self, steady, final):
        self.steady, self.final = steady, final
        self.burst, self.dumped = threading.Event(), threading.Event()
        self.opened = 0

    def open(self):
        self.opened += 1
        if self.opened > 1:
            raise DeviceError("device gone")
        return self

    def close(self):
        pass

    def items(self):
        k = 0
        while not self.burst.is_set():
            yield self.steady(k)
            k += 1
            time.sleep(0.005)
        yield from self.final(k)
        self.dumped.set()
        raise DeviceError("killed mid-stream")


def _frame(t, k, mark=1000):
    depth = np.full((12, 16), mark, np.uint16)
    return CameraFrame(t, depth, None, None, 0.001, k, t - 0.004, CAM if k == 0 else None)


class _Camera(_Dying):
    def frames(self):
        return self.items()


class _Tracker(_Dying, PoseSource):
    def __init__(self, steady, final):
        _Dying.__init__(self, steady, final)
        PoseSource.__init__(self)

    def samples(self):
        return self.items()


def test_last_rows_keep_the_guarantees_when_the_sources_die(tmp_path):
    pose = lambda x: np.array([[1, 0, 0, x], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    cam = _Camera(lambda k: _frame(time.monotonic(), k),
                  lambda k: [_frame(time.monotonic(), k + i, 3000 + i) for i in range(5)])

    def tail_poses(k):
        t = time.monotonic()
        # same host time repeated and going backwards, a new device, a 10 cm jump: all in the tail
        return [PoseSample(t, pose(0.0), True, "steady", t - 0.001),
                PoseSample(t, pose(0.0), True, "tail-only", t - 0.001),
                PoseSample(t - 0.5, pose(0.1), True, "tail-only", t - 0.501),
                PoseSample(t + 0.001, pose(0.1), True, "tail-only", t)]

    trk = _Tracker(lambda k: PoseSample(time.monotonic(), pose(0.0), True, "steady", time.monotonic() - 0.001),
                   tail_poses)
    calls = []

    def status(st):
        # runs on the main loop's thread: while it blocks, both sources dump their last burst and die
        calls.append(st)
        if len(calls) == 2:
            cam.burst.set()
            trk.burst.set()
            assert cam.dumped.wait(5) and trk.dumped.wait(5)
            rec.stop()

    rec = Recorder(cam, tmp_path / "s", trk, status=status, status_interval=0.05, duration=30)
    summary = rec.run()
    assert summary.interrupted
    s = open_session(tmp_path / "s")
    # the rows as written (the reader would sort and drop what the recorder got wrong)
    t_rows = np.loadtxt(tmp_path / "s" / "poses.csv", delimiter=",", skiprows=1, usecols=0)
    assert len(t_rows) == summary.poses == len(s.poses.t)
    assert np.all(np.diff(t_rows) > 0), "pose rows must be strictly increasing to the last"
    marks = [int(round(s.load_frame(f).depth_m[0, 0] * 1000)) for f in s.frames]
    assert marks[-5:] == [3000, 3001, 3002, 3003, 3004], "the last burst of frames is lost"
    assert np.all(np.diff([f.t for f in s.frames]) > 0)
    tracker = s.devices["tracker"]
    assert tracker["ids"] == ["steady", "tail-only"]
    assert tracker["latency"]["samples"] == summary.poses
    assert s.devices["camera"]["latency"]["samples"] == len(s.frames)
    assert s.meta["recording"]["tracker_jumps"] >= 1 and s.meta["recording"]["complete"] is True
