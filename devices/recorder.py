"""Live recording: one reader thread per device, one host clock, one writer.

Every sample is stamped on the host monotonic clock when it arrives (``time.monotonic``); session
times are ``t_host - t0 - nominal_latency_s`` with ``t0`` and the matching Unix time stored in
``session.json`` (``clock``); ``nominal_latency_s`` is the device's known fixed delay (0 unless the
backend knows better) and is what ``devices.<name>.latency_s`` reports (subtracted already). The
device's own timestamps are used to measure the delivery delay on top of it,
``median(t_host - t_device) - min(t_host - t_device)`` (the delay above the fastest delivery seen),
stored as ``devices.<name>.latency`` for diagnosis (not subtracted: it varies sample to sample).

Only the main thread touches the :class:`scanmap.session.SessionWriter` (crash safe: frames renamed
into place before their row, CSVs appended and flushed within 0.2 s). A device that raises
DeviceError is closed and reopened with exponential backoff (0.2 s doubling to 5 s); the outage is
recorded in ``session.json`` ``gaps``. Status goes to a callback (the CLI prints it), never to a
stream from here.
"""
from __future__ import annotations

import queue
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from devices.trackers.base import BackendMissing
from scanmap.errors import DeviceError, ScanmapError, warn
from scanmap.faults import is_jump_step, position_held

BACKOFF_START, BACKOFF_MAX = 0.2, 5.0


@dataclass
class Gap:
    device: str
    t_start: float
    t_end: float | None
    error: str


class DeviceReader(threading.Thread):
    """Runs ``source.open(); for x in iterate(source): push(x)`` with reconnects until stopped."""

    def __init__(self, name: str, source, iterate: Callable, out: queue.Queue, stop: threading.Event,
                 clock=time.monotonic, drop_oldest: bool = True):
        super().__init__(name=f"reader-{name}", daemon=True)
        self.dev, self.source, self.iterate, self.out, self.stop_ev = name, source, iterate, out, stop
        self.clock = clock
        self.drop_oldest = drop_oldest
        self.gaps: list[Gap] = []
        self.connected = threading.Event()
        self.overflow = 0
        self.last_error: str | None = None
        self.fatal: str | None = None

    def push(self, item) -> None:
        try:
            self.out.put_nowait(item)
        except queue.Full:
            # the writer is behind: keep the newest data, count what is lost
            self.overflow += 1
            if self.drop_oldest:
                try:
                    self.out.get_nowait()
                except queue.Empty:
                    pass
                self.out.put_nowait(item)

    def run(self) -> None:
        backoff = BACKOFF_START
        gap: Gap | None = None
        first = True
        while not self.stop_ev.is_set():
            try:
                self.source.open()
                self.connected.set()
                if gap is not None:
                    gap.t_end = self.clock()
                    gap = None
                backoff = BACKOFF_START
                first = False
                for item in self.iterate(self.source):
                    if self.stop_ev.is_set():
                        break
                    self.push(item)
            except DeviceError as e:
                self.last_error = str(e)
                if isinstance(e, BackendMissing):
                    self.fatal = self.last_error        # a missing package does not come back
                    break
            except Exception as e:  # noqa: BLE001 - a reader must never take the recording down
                self.last_error = f"{type(e).__name__}: {e}"
                if first:
                    self.fatal = self.last_error
            finally:
                self.connected.clear()
                try:
                    self.source.close()
                except Exception:   # noqa: BLE001
                    pass
            if self.stop_ev.is_set():
                break
            if gap is None:
                gap = Gap(self.dev, self.clock(), None, self.last_error or "stream ended")
                self.gaps.append(gap)
                warn(f"{self.dev}: {gap.error}; reconnecting")
            self.stop_ev.wait(backoff)
            backoff = min(backoff * 2, BACKOFF_MAX)
        if gap is not None and gap.t_end is None:
            gap.t_end = self.clock()


class LatencyEstimator:
    def __init__(self, nominal_s: float = 0.0, keep: int = 2000):
        self.nominal = nominal_s
        self.off: deque = deque(maxlen=keep)
        self.min_off = np.inf

    def add(self, t_host: float, t_device: float | None) -> None:
        if t_device is None:
            return
        o = t_host - t_device
        self.off.append(o)
        self.min_off = min(self.min_off, o)

    def to_dict(self) -> dict:
        if not self.off:
            return {"nominal_s": self.nominal, "method": "no device clock"}
        o = np.asarray(self.off)
        # the device clock may drift against ours; use the recent window's own minimum
        return {"delivery_delay_s": round(float(np.median(o) - o.min()), 6), "jitter_s": round(float(np.std(o)), 6),
                "nominal_s": self.nominal, "samples": len(o),
                "method": "median(t_host - t_device) - min(t_host - t_device) over the last samples"}


class TrackerMonitor:
    """Flags a frozen tracker (valid poses holding their position for > ``frozen_s``, even while the
    orientation moves) and jumps (speed > ``jump_mps`` over a step of more than ``jump_m``), by the
    definitions of scanmap.faults."""

    def __init__(self, frozen_s: float = 0.3, jump_m: float = 0.005, jump_mps: float = 3.0):
        self.frozen_s, self.jump_m, self.jump_mps = frozen_s, jump_m, jump_mps
        self.last_p = None
        self.last_t = None
        self.same_since = None
        self.jumps = 0
        self.frozen_events = 0
        self._frozen = False
        self.last_jump_t = -np.inf

    def add(self, t: float, T: np.ndarray, valid: bool) -> None:
        if not valid:
            self.last_p = None
            self.same_since = None
            self._frozen = False
            return
        p = T[:3, 3]
        if self.last_p is not None:
            step = float(np.linalg.norm(p - self.last_p))
            dt = max(t - self.last_t, 1e-4)
            if position_held(self.last_p, p):     # a held position, whatever the gyro does
                if self.same_since is None:
                    self.same_since = self.last_t
                elif t - self.same_since > self.frozen_s and not self._frozen:
                    self._frozen = True
                    self.frozen_events += 1
            else:
                self.same_since = None
                self._frozen = False
                if is_jump_step(step, dt, self.jump_m, self.jump_mps):
                    self.jumps += 1
                    self.last_jump_t = t
        self.last_p, self.last_t = p.copy(), t

    def warnings(self, now: float) -> list[str]:
        w = []
        if self._frozen:
            w.append("tracker FROZEN (identical poses)")
        if now - self.last_jump_t < 2.0:
            w.append("tracker JUMPING")
        return w


@dataclass
class Status:
    t: float
    frames: int
    camera_fps: float
    tracker_hz: float
    valid_share: float
    dropped: int
    disk_mb_s: float
    warnings: list[str] = field(default_factory=list)

    def line(self) -> str:
        s = (f"{self.t:7.1f} s  frames {self.frames:6d}  camera {self.camera_fps:5.1f} fps  "
             f"tracker {self.tracker_hz:6.1f} Hz  valid {100 * self.valid_share:5.1f} %  "
             f"dropped {self.dropped}  disk {self.disk_mb_s:5.2f} MB/s")
        return s + ("  WARNING: " + "; ".join(self.warnings) if self.warnings else "")


@dataclass
class RecordSummary:
    path: str
    frames: int
    poses: int
    duration_s: float
    dropped_frames: int
    gaps: list
    interrupted: bool
    warnings: list[str]


def _drain(q: queue.Queue) -> list:
    """Everything queued right now, oldest first, without waiting."""
    out = []
    while True:
        try:
            out.append(q.get_nowait())
        except queue.Empty:
            return out


def _camera_items(cam):
    return cam.frames()


def _pose_items(src):
    return src.samples()


class Recorder:
    """Records ``camera`` (an object with open/frames/close, e.g. IfmCamera) and an optional pose source."""

    def __init__(self, camera, out, tracker=None, *, frames: int | None = None, duration: float | None = None,
                 T_tracker_camera: np.ndarray | None = None, status: Callable[[Status], None] | None = None,
                 status_interval: float = 1.0, first_frame_timeout: float = 10.0, clock=time.monotonic,
                 camera_info: dict | None = None, fallback_camera: Callable | None = None):
        self.camera, self.tracker, self.out = camera, tracker, out
        self.max_frames, self.duration = frames, duration
        self.T_tracker_camera = T_tracker_camera
        self.status_cb, self.status_interval = status, status_interval
        self.first_frame_timeout = first_frame_timeout
        self.clock = clock
        self.camera_info = camera_info or {}
        self.fallback_camera = fallback_camera
        self.stop_event = threading.Event()

    def stop(self) -> None:
        self.stop_event.set()

    def run(self) -> RecordSummary:
        from scanmap.camera import CameraModel
        from scanmap.session import SessionWriter

        stop = threading.Event()
        cam_q: queue.Queue = queue.Queue(maxsize=200)
        pose_q: queue.Queue = queue.Queue(maxsize=250 * 60)
        cam_r = DeviceReader("camera", self.camera, _camera_items, cam_q, stop, self.clock)
        readers = [cam_r]
        pose_r = None
        if self.tracker is not None:
            pose_r = DeviceReader("tracker", self.tracker, _pose_items, pose_q, stop, self.clock, drop_oldest=False)
            readers.append(pose_r)
        t0 = self.clock()
        t0_unix = time.time()
        for r in readers:
            r.start()
        writer = None
        interrupted = False
        cam_lat = LatencyEstimator(getattr(self.camera, "nominal_latency_s", 0.0))
        trk_lat = LatencyEstimator(getattr(self.tracker, "nominal_latency_s", 0.0))
        monitor = TrackerMonitor()
        dropped = 0
        last_fc = None
        n_poses = n_valid = 0
        last_pose_t = -np.inf
        device_ids: set[str] = set()
        all_warnings: list[str] = []
        try:
            # the camera model comes with the first frame (calibration chunks): wait for it
            first = None
            deadline = self.clock() + self.first_frame_timeout
            while first is None:
                if self.stop_event.is_set():
                    raise KeyboardInterrupt
                if cam_r.fatal:
                    raise DeviceError(f"camera: {cam_r.fatal}")
                try:
                    first = cam_q.get(timeout=0.1)
                except queue.Empty:
                    if self.clock() > deadline:
                        raise DeviceError(f"no camera frame within {self.first_frame_timeout:.0f} s"
                                          + (f": {cam_r.last_error}" if cam_r.last_error else "")) from None
            if pose_r is not None:
                # start once the tracker delivers too, so a session does not begin without poses
                while pose_q.empty() and self.clock() < deadline and not self.stop_event.is_set():
                    if pose_r.fatal:
                        raise DeviceError(f"tracker: {pose_r.fatal}")
                    time.sleep(0.02)
                if pose_q.empty():
                    warn("tracker has not delivered a sample yet"
                         + (f" ({pose_r.last_error})" if pose_r.last_error else "") + "; recording and retrying")
            model = first.camera
            if model is None:
                h, w = first.depth_raw.shape
                model = self.fallback_camera(w, h) if self.fallback_camera else None
                if model is None:
                    raise DeviceError("camera sent no calibration chunks and no fallback model was given")
                warn("camera sent no calibration chunks: using the nominal O3D model (fx, fy from the datasheet field of view)")
            if model.depth_scale != first.depth_scale:
                model = CameraModel(**{**model.to_dict(), "distortion": tuple(model.distortion),
                                       "depth_scale": first.depth_scale})
            self._devices = {"camera": {**self.camera_info, "width": model.width, "height": model.height,
                                        "latency_s": cam_lat.nominal}}
            if self.tracker is not None:
                self._devices["tracker"] = {**self.tracker.describe(), "latency_s": trk_lat.nominal}
            devices = self._devices
            writer = SessionWriter(self.out, model, T_tracker_camera=self.T_tracker_camera,
                                   tracking_frame=getattr(self.tracker, "tracking_frame", "lighthouse"),
                                   devices=devices,
                                   extra={"clock": {"kind": "host monotonic", "t0_monotonic": t0, "t0_unix": t0_unix},
                                          "recording": {"complete": False}})
            # frames that queued up while waiting for the tracker are before the start: keep the newest
            pending_frames = ([first] + _drain(cam_q))[-1:]
            last_fc = pending_frames[0].frame_count - 1
            t_status = self.clock()
            st_frames = st_poses = st_valid = 0
            st_bytes = 0
            t_meta = self.clock()
            t_start_rec = self.clock()
            need_flush = True
            while True:
                if self.stop_event.is_set():
                    interrupted = True
                    break
                try:
                    pending_frames.append(cam_q.get(timeout=0.02))
                except queue.Empty:
                    pass
                pending_frames += _drain(cam_q)
                # poses first: a frame's row should not land before the poses around it
                batch = _drain(pose_q)
                if batch:
                    ts = np.array([s.t_host - t0 - trk_lat.nominal for s in batch])
                    # readers deliver in order; guarantee strictly increasing rows whatever the backend
                    for i in range(len(ts)):
                        if ts[i] <= last_pose_t:
                            ts[i] = last_pose_t + 1e-5
                        last_pose_t = ts[i]
                    Ts = np.stack([s.T_tracking_tracker for s in batch])
                    vs = np.array([s.valid for s in batch])
                    writer.add_poses(ts, Ts, vs)
                    for s in batch:
                        trk_lat.add(s.t_host, s.t_device)
                        monitor.add(s.t_host, s.T_tracking_tracker, s.valid)
                        device_ids.add(s.device_id)
                    n_poses += len(batch)
                    n_valid += int(vs.sum())
                    st_poses += len(batch)
                    st_valid += int(vs.sum())
                for f in pending_frames:
                    if self.max_frames is not None and writer.frames_written >= self.max_frames:
                        break
                    if last_fc is not None and f.frame_count > last_fc + 1:
                        dropped += f.frame_count - last_fc - 1
                    last_fc = f.frame_count
                    amp = f.amplitude if f.amplitude is not None and f.amplitude.shape == f.depth_raw.shape else None
                    conf = f.confidence if f.confidence is not None and f.confidence.shape == f.depth_raw.shape else None
                    if f.depth_raw.shape != (model.height, model.width):
                        warn(f"skipping a {f.depth_raw.shape[1]}x{f.depth_raw.shape[0]} frame in a "
                             f"{model.width}x{model.height} recording")
                        continue
                    writer.add_frame(f.t_host - t0 - cam_lat.nominal, f.depth_raw, amp, conf)
                    cam_lat.add(f.t_host, f.t_device)
                    st_frames += 1
                pending_frames = []
                if need_flush and writer.frames_written and (writer.poses_written or self.tracker is None):
                    # the first rows reach the OS at once: a kill right after the start still leaves
                    # a session with a frame and a pose, which `scanmap info` accepts
                    writer.flush()
                    need_flush = False
                now = self.clock()
                if now - t_status >= self.status_interval:
                    dt = now - t_status
                    warns = monitor.warnings(now)
                    for r in readers:
                        if not r.connected.is_set() and r.gaps:
                            warns.append(f"{r.dev} disconnected ({r.last_error}); retrying")
                    if cam_r.overflow:
                        warns.append(f"writer behind: {cam_r.overflow} frames lost")
                    if self.tracker is not None and st_poses == 0:
                        warns.append("no tracker samples")
                    all_warnings.extend(w for w in warns if w not in all_warnings)
                    if self.status_cb:
                        self.status_cb(Status(now - t0, writer.frames_written, st_frames / dt, st_poses / dt,
                                              (st_valid / st_poses) if st_poses else 0.0,
                                              dropped + cam_r.overflow, (writer.bytes_written - st_bytes) / dt / 1e6, warns))
                    st_frames = st_poses = st_valid = 0
                    st_bytes = writer.bytes_written
                    t_status = now
                if now - t_meta >= 5.0:
                    writer.update_meta(**self._meta(readers, t0, cam_lat, trk_lat, dropped + cam_r.overflow,
                                                    device_ids, monitor, False))
                    t_meta = now
                if self.max_frames is not None and writer.frames_written >= self.max_frames:
                    break
                if self.duration is not None and now - t_start_rec >= self.duration:
                    break
                if cam_r.fatal:
                    raise DeviceError(f"camera: {cam_r.fatal}")
        except KeyboardInterrupt:
            interrupted = True
        finally:
            stop.set()
            for r in readers:
                r.join(timeout=3)
            if writer is not None:
                # what the readers queued before stopping is recorded too
                rest = _drain(pose_q)
                if rest:
                    writer.add_poses(np.array([s.t_host - t0 - trk_lat.nominal for s in rest]),
                                     np.stack([s.T_tracking_tracker for s in rest]), np.array([s.valid for s in rest]))
                    n_poses += len(rest)
                writer.update_meta(**self._meta(readers, t0, cam_lat, trk_lat, dropped + cam_r.overflow,
                                                device_ids, monitor, True))
                writer.close()
        if writer is None:
            raise ScanmapError("recording stopped before the first camera frame")
        gaps = [g.__dict__ for r in readers for g in r.gaps]
        return RecordSummary(str(self.out), writer.frames_written, n_poses, self.clock() - t0,
                             dropped + cam_r.overflow, gaps, interrupted, all_warnings)

    def _meta(self, readers, t0, cam_lat, trk_lat, dropped, device_ids, monitor, complete) -> dict:
        devices = {k: dict(v) for k, v in self._devices.items()}
        for r, lat in zip(readers, (cam_lat, trk_lat)):
            d = devices.setdefault(r.dev, {})
            d["latency"] = lat.to_dict()
            d["gaps"] = [{"t_start": round(g.t_start - t0, 3),
                          "t_end": None if g.t_end is None else round(g.t_end - t0, 3), "error": g.error}
                         for g in r.gaps]
        if self.tracker is not None:
            devices["tracker"]["ids"] = sorted(device_ids)
            devices["tracker"].update(self.tracker.describe())
        return {"devices": devices,
                "recording": {"complete": complete, "dropped_frames": dropped,
                              "tracker_jumps": monitor.jumps, "tracker_frozen_events": monitor.frozen_events}}
