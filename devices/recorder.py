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

import dataclasses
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


def _reference_items(src):
    """A source of the reference tracker alone: every sample is the reference's."""
    return (dataclasses.replace(s, reference=True) for s in src.samples())


class _Live:
    """One recording once its writer is open. The main loop and the final drain both write through
    :meth:`write_poses` and :meth:`write_frames`, so the last rows keep every guarantee of the first:
    strictly increasing times, latency measured, the live monitor fed, device ids collected."""

    def __init__(self, writer, model, t0: float, cam_lat: LatencyEstimator, trk_lat: LatencyEstimator,
                 monitor: TrackerMonitor, max_frames: int | None):
        self.writer, self.model, self.t0 = writer, model, t0
        self.cam_lat, self.trk_lat, self.monitor = cam_lat, trk_lat, monitor
        self.max_frames = max_frames
        self.last_pose_t = -np.inf
        self.last_fc: int | None = None
        self.dropped = 0
        self.device_ids: set[str] = set()
        self.n_poses = 0
        self.window = {"frames": 0, "poses": 0, "valid": 0}   # counts since the last status line
        self.reference: str | None = None     # the reference tracker's serial (record --reference)
        self.last_ref_t = -np.inf
        self.n_reference = 0

    def full(self) -> bool:
        return self.max_frames is not None and self.writer.frames_written >= self.max_frames

    def _times(self, batch: list, last: float) -> np.ndarray:
        ts = np.array([s.t_host - self.t0 - self.trk_lat.nominal for s in batch])
        # readers deliver in order; guarantee strictly increasing rows whatever the backend
        for i in range(len(ts)):
            if ts[i] <= last:
                ts[i] = last + 1e-5
            last = ts[i]
        return ts

    def write_reference(self, batch: list) -> None:
        """The reference tracker's samples, into poses_reference.csv on the same clock."""
        ts = self._times(batch, self.last_ref_t)
        self.last_ref_t = float(ts[-1])
        self.writer.add_reference_poses(ts, np.stack([s.T_tracking_tracker for s in batch]),
                                        np.array([s.valid for s in batch]), serial=self.reference)
        self.n_reference += len(batch)

    def write_poses(self, batch: list) -> None:
        if any(s.reference for s in batch):
            self.write_reference([s for s in batch if s.reference])
            batch = [s for s in batch if not s.reference]
        if not batch:
            return
        ts = self._times(batch, self.last_pose_t)
        self.last_pose_t = float(ts[-1])
        vs = np.array([s.valid for s in batch])
        self.writer.add_poses(ts, np.stack([s.T_tracking_tracker for s in batch]), vs)
        for s in batch:
            self.trk_lat.add(s.t_host, s.t_device)
            self.monitor.add(s.t_host, s.T_tracking_tracker, s.valid)
            self.device_ids.add(s.device_id)
        self.n_poses += len(batch)
        self.window["poses"] += len(batch)
        self.window["valid"] += int(vs.sum())

    def write_frames(self, frames: list) -> None:
        model = self.model
        for f in frames:
            if self.full():
                break
            if self.last_fc is not None and f.frame_count > self.last_fc + 1:
                self.dropped += f.frame_count - self.last_fc - 1
            self.last_fc = f.frame_count
            if f.depth_raw.shape != (model.height, model.width):
                warn(f"skipping a {f.depth_raw.shape[1]}x{f.depth_raw.shape[0]} frame in a "
                     f"{model.width}x{model.height} recording")
                continue
            amp = f.amplitude if f.amplitude is not None and f.amplitude.shape == f.depth_raw.shape else None
            conf = f.confidence if f.confidence is not None and f.confidence.shape == f.depth_raw.shape else None
            self.writer.add_frame(f.t_host - self.t0 - self.cam_lat.nominal, f.depth_raw, amp, conf)
            self.cam_lat.add(f.t_host, f.t_device)
            self.window["frames"] += 1


class Recorder:
    """Records ``camera`` (an object with open/frames/close, e.g. IfmCamera) and an optional pose source."""

    def __init__(self, camera, out, tracker=None, *, frames: int | None = None, duration: float | None = None,
                 T_tracker_camera: np.ndarray | None = None, status: Callable[[Status], None] | None = None,
                 status_interval: float = 1.0, first_frame_timeout: float = 10.0, clock=time.monotonic,
                 camera_info: dict | None = None, fallback_camera: Callable | None = None,
                 reference: str | None = None, reference_source=None):
        self.camera, self.tracker, self.out = camera, tracker, out
        self.max_frames, self.duration = frames, duration
        self.T_tracker_camera = T_tracker_camera
        self.status_cb, self.status_interval = status, status_interval
        self.first_frame_timeout = first_frame_timeout
        self.clock = clock
        self.camera_info = camera_info or {}
        self.fallback_camera = fallback_camera
        # a static reference tracker: its samples come from the tracker's source (PoseSample.reference)
        # or from a source of its own, read by a third reader
        self.reference, self.reference_source = reference, reference_source
        self.stop_event = threading.Event()

    def stop(self) -> None:
        self.stop_event.set()

    def run(self) -> RecordSummary:
        stop = threading.Event()
        self._cam_q: queue.Queue = queue.Queue(maxsize=200)
        self._pose_q: queue.Queue = queue.Queue(maxsize=250 * 60)
        self._pending: list = []     # frames taken from the camera queue, not yet written
        readers = self._readers(stop)
        t0, t0_unix = self.clock(), time.time()
        for r in readers:
            r.start()
        live = None
        interrupted = False
        all_warnings: list[str] = []
        try:
            deadline = self.clock() + self.first_frame_timeout
            first = self._first_frame(readers[0], deadline)
            self._wait_for_tracker(readers[1] if len(readers) > 1 else None, deadline)
            live = self._open_writer(first, t0, t0_unix)
            interrupted = self._loop(live, readers, all_warnings)
        except KeyboardInterrupt:
            interrupted = True
        finally:
            stop.set()
            for r in readers:
                r.join(timeout=3)
            if live is not None:
                self._finish(live, readers)
        if live is None:
            raise ScanmapError("recording stopped before the first camera frame")
        gaps = [g.__dict__ for r in readers for g in r.gaps]
        return RecordSummary(str(self.out), live.writer.frames_written, live.n_poses, self.clock() - t0,
                             live.dropped + readers[0].overflow, gaps, interrupted, all_warnings)

    # -- the steps of run(), in order

    def _readers(self, stop: threading.Event) -> list[DeviceReader]:
        """The camera's reader, then the tracker's if there is one (not started)."""
        readers = [DeviceReader("camera", self.camera, _camera_items, self._cam_q, stop, self.clock)]
        if self.tracker is not None:
            readers.append(DeviceReader("tracker", self.tracker, _pose_items, self._pose_q, stop, self.clock,
                                        drop_oldest=False))
        if self.reference_source is not None:
            readers.append(DeviceReader("reference", self.reference_source, _reference_items, self._pose_q, stop,
                                        self.clock, drop_oldest=False))
        return readers

    def _first_frame(self, cam_r: DeviceReader, deadline: float):
        """The camera model comes with the first frame (calibration chunks): wait for it."""
        while True:
            if self.stop_event.is_set():
                raise KeyboardInterrupt
            if cam_r.fatal:
                raise DeviceError(f"camera: {cam_r.fatal}")
            try:
                return self._cam_q.get(timeout=0.1)
            except queue.Empty:
                if self.clock() > deadline:
                    raise DeviceError(f"no camera frame within {self.first_frame_timeout:.0f} s"
                                      + (f": {cam_r.last_error}" if cam_r.last_error else "")) from None

    def _wait_for_tracker(self, pose_r: DeviceReader | None, deadline: float) -> None:
        """Start once the tracker delivers too, so a session does not begin without poses."""
        if pose_r is None:
            return
        while self._pose_q.empty() and self.clock() < deadline and not self.stop_event.is_set():
            if pose_r.fatal:
                raise DeviceError(f"tracker: {pose_r.fatal}")
            time.sleep(0.02)
        if self._pose_q.empty():
            warn("tracker has not delivered a sample yet"
                 + (f" ({pose_r.last_error})" if pose_r.last_error else "") + "; recording and retrying")

    def _camera_model(self, first):
        from scanmap.camera import CameraModel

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
        return model

    def _open_writer(self, first, t0: float, t0_unix: float) -> _Live:
        from scanmap.session import SessionWriter

        model = self._camera_model(first)
        cam_lat = LatencyEstimator(getattr(self.camera, "nominal_latency_s", 0.0))
        trk_lat = LatencyEstimator(getattr(self.tracker, "nominal_latency_s", 0.0))
        self._devices = {"camera": {**self.camera_info, "width": model.width, "height": model.height,
                                    "latency_s": cam_lat.nominal}}
        if self.tracker is not None:
            self._devices["tracker"] = {**self.tracker.describe(), "latency_s": trk_lat.nominal}
        writer = SessionWriter(self.out, model, T_tracker_camera=self.T_tracker_camera,
                               tracking_frame=getattr(self.tracker, "tracking_frame", "lighthouse"),
                               devices=self._devices,
                               extra={"clock": {"kind": "host monotonic", "t0_monotonic": t0, "t0_unix": t0_unix},
                                      "recording": {"complete": False}})
        live = _Live(writer, model, t0, cam_lat, trk_lat, TrackerMonitor(), self.max_frames)
        live.reference = self.reference
        if self.reference is not None:
            self._devices["reference"] = {"serial": self.reference, **(self.reference_source.describe()
                                                                      if self.reference_source is not None else {})}
        # frames that queued up while waiting for the tracker are before the start: keep the newest
        self._pending = ([first] + _drain(self._cam_q))[-1:]
        live.last_fc = self._pending[0].frame_count - 1
        return live

    def _loop(self, live: _Live, readers: list[DeviceReader], all_warnings: list[str]) -> bool:
        """Write until a limit, a stop or a fatal camera error; returns whether it was interrupted."""
        cam_r = readers[0]
        t_status = t_meta = t_start = self.clock()
        st_bytes = 0
        need_flush = True
        while True:
            if self.stop_event.is_set():
                return True
            try:
                self._pending.append(self._cam_q.get(timeout=0.02))
            except queue.Empty:
                pass
            self._pending += _drain(self._cam_q)
            # poses first: a frame's row should not land before the poses around it
            live.write_poses(_drain(self._pose_q))
            live.write_frames(self._pending)
            self._pending = []
            writer = live.writer
            if need_flush and writer.frames_written and (writer.poses_written or self.tracker is None):
                # the first rows reach the OS at once: a kill right after the start still leaves
                # a session with a frame and a pose, which `scanmap info` accepts
                writer.flush()
                need_flush = False
            now = self.clock()
            if now - t_status >= self.status_interval:
                self._status(live, readers, now, now - t_status, writer.bytes_written - st_bytes, all_warnings)
                st_bytes, t_status = writer.bytes_written, now
            if now - t_meta >= 5.0:
                writer.update_meta(**self._meta(readers, live.t0, live.cam_lat, live.trk_lat,
                                                live.dropped + cam_r.overflow, live.device_ids, live.monitor, False))
                t_meta = now
            if live.full() or (self.duration is not None and now - t_start >= self.duration):
                return False
            if cam_r.fatal:
                raise DeviceError(f"camera: {cam_r.fatal}")

    def _status(self, live: _Live, readers: list[DeviceReader], now: float, dt: float, new_bytes: int,
                all_warnings: list[str]) -> None:
        """One status line (to the callback) for the last ``dt`` seconds; its warnings are kept."""
        cam_r = readers[0]
        w = live.window
        warns = live.monitor.warnings(now)
        for r in readers:
            if not r.connected.is_set() and r.gaps:
                warns.append(f"{r.dev} disconnected ({r.last_error}); retrying")
        if cam_r.overflow:
            warns.append(f"writer behind: {cam_r.overflow} frames lost")
        if self.tracker is not None and w["poses"] == 0:
            warns.append("no tracker samples")
        if self.reference is not None and live.n_reference == 0:
            warns.append(f"no samples of the reference tracker {self.reference}")
        all_warnings.extend(x for x in warns if x not in all_warnings)
        if self.status_cb:
            self.status_cb(Status(now - live.t0, live.writer.frames_written, w["frames"] / dt, w["poses"] / dt,
                                  (w["valid"] / w["poses"]) if w["poses"] else 0.0,
                                  live.dropped + cam_r.overflow, new_bytes / dt / 1e6, warns))
        live.window = {"frames": 0, "poses": 0, "valid": 0}

    def _finish(self, live: _Live, readers: list[DeviceReader]) -> None:
        """What the readers queued before they stopped is recorded too, through the main loop's path
        (poses first, then frames up to the frame limit); then the final metadata."""
        live.write_poses(_drain(self._pose_q))
        live.write_frames(self._pending + _drain(self._cam_q))
        self._pending = []
        if self.reference is not None and live.n_reference == 0:
            warn(f"the reference tracker {self.reference} delivered no samples: the session has no poses_reference.csv")
        live.writer.update_meta(**self._meta(readers, live.t0, live.cam_lat, live.trk_lat,
                                             live.dropped + readers[0].overflow, live.device_ids, live.monitor,
                                             True))
        live.writer.close()

    def _meta(self, readers, t0, cam_lat, trk_lat, dropped, device_ids, monitor, complete) -> dict:
        devices = {k: dict(v) for k, v in self._devices.items()}
        for r, lat in zip(readers, (cam_lat, trk_lat, None)):
            d = devices.setdefault(r.dev, {})
            if lat is not None:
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
