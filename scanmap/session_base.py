"""What every session format shares on the reading side: :class:`Session`, the interface the
pipelines see, with its :class:`FrameRecord`, :class:`Frame` and :class:`PoseStream`, and
:func:`read_png`.

Formats build on this module: :mod:`scanmap.session` (the native folder, its writer, and
``open_session``, which picks the format) and :mod:`scanmap.importers` (TUM RGB-D, Redwood).
Imports run one way: session_base <- importers <- session.
"""
from __future__ import annotations

import copy
import dataclasses
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Iterator

import numpy as np

from scanmap import geometry, safeio
from scanmap.camera import CameraModel
from scanmap.config import PosesConfig
from scanmap.errors import SessionError, warn

# A pose query farther than this from the nearest valid samples has no trustworthy pose; the number
# is the [poses] setting's default, so a caller without a config agrees with the pipelines.
DEFAULT_MAX_POSE_GAP_S = PosesConfig().max_pose_gap_s


@dataclass
class FrameRecord:
    """One row of ``frames.csv``; paths are relative to the session (or absolute for imports)."""

    index: int
    t: float
    depth: str
    amplitude: str = ""
    confidence: str | None = None


@dataclass
class Frame:
    """A loaded frame: depth in metres ``(H, W) float32`` (0 = invalid), amplitude ``(H, W) uint16``
    and confidence ``(H, W) uint8`` (bit 0 set = invalid) where the session has them."""

    index: int
    t: float
    depth_m: np.ndarray
    amplitude: np.ndarray | None = None
    confidence: np.ndarray | None = None

    @property
    def valid(self) -> np.ndarray:
        """``(H, W) bool``: finite positive depth and, where known, confidence bit 0 clear."""
        ok = np.isfinite(self.depth_m) & (self.depth_m > 0)
        if self.confidence is not None:
            ok &= (self.confidence & 1) == 0
        return ok


class FrameCache:
    """Decoded frames up to ``max_bytes``. Once full it keeps what it holds and adds nothing: the
    passes of a reconstruction read the frames in the same order, and evicting the oldest for the
    newest (LRU) would make every later pass miss them all.

    A depth map that is its recorded integers times the depth scale (every format's) is kept as those
    integers, uint16, and made float32 again when read: the same values in half the bytes (a
    640 x 480 frame: 1.2 instead of 1.8 MB with its amplitude), for a multiplication per read."""

    def __init__(self, max_bytes: int):
        self.max_bytes = int(max_bytes)
        self.bytes = 0
        self.hits = self.misses = 0
        self._frames: dict = {}
        self._lock = threading.Lock()     # stages of one session may read frames from two threads

    def get(self, key) -> Frame | None:
        with self._lock:
            entry = self._frames.get(key)
            if entry is None:
                self.misses += 1
            else:
                self.hits += 1
        if entry is None:
            return None
        frame, raw, scale = entry
        if raw is None:
            return frame
        depth_m = raw.astype(np.float32) * np.float32(scale)
        depth_m.flags.writeable = False
        return Frame(frame.index, frame.t, depth_m, frame.amplitude, frame.confidence)

    def put(self, key, frame: Frame, depth_scale: float | None = None) -> None:
        raw = _as_recorded(frame.depth_m, depth_scale)
        arrays = [a for a in (frame.depth_m if raw is None else raw, frame.amplitude, frame.confidence) if a is not None]
        size = sum(a.nbytes for a in arrays)
        with self._lock:
            if key in self._frames or self.bytes + size > self.max_bytes:
                return
            for a in arrays + [frame.depth_m]:
                a.flags.writeable = False     # shared by every pass: a caller that writes into one fails loudly
            self._frames[key] = (frame if raw is None else dataclasses.replace(frame, depth_m=None), raw, depth_scale)
            self.bytes += size


def _as_recorded(depth_m: np.ndarray, depth_scale: float | None) -> np.ndarray | None:
    """The uint16 image whose float32 product with depth_scale is exactly depth_m (H, W) float32, or None."""
    if depth_scale is None or not depth_scale > 0 or depth_m.dtype != np.float32:
        return None
    with np.errstate(invalid="ignore", over="ignore"):
        raw = np.rint(depth_m / np.float32(depth_scale))
    if not (np.isfinite(raw).all() and raw.min(initial=0) >= 0 and raw.max(initial=0) <= 65535):
        return None
    raw = raw.astype(np.uint16)
    return raw if np.array_equal(raw.astype(np.float32) * np.float32(depth_scale), depth_m) else None


@dataclass
class PoseStream:
    """A tracker's pose stream: times ``(n,)`` s, poses ``T_tracking_tracker (n, 4, 4)``, valid ``(n,) bool``."""

    t: np.ndarray
    T_tracking_tracker: np.ndarray
    valid: np.ndarray

    def __post_init__(self) -> None:
        self.t = np.asarray(self.t, dtype=float).reshape(-1)
        self.T_tracking_tracker = np.asarray(self.T_tracking_tracker, dtype=float).reshape(-1, 4, 4)
        self.valid = np.asarray(self.valid, dtype=bool).reshape(-1)
        if not (len(self.t) == len(self.T_tracking_tracker) == len(self.valid)):
            raise SessionError(f"pose stream arrays differ in length: {len(self.t)}, {len(self.T_tracking_tracker)}, {len(self.valid)}")

    def __len__(self) -> int:
        return len(self.t)

    @property
    def positions(self) -> np.ndarray:
        """Tracker positions ``(n, 3)`` in the tracking frame."""
        return self.T_tracking_tracker[:, :3, 3]

    def at(self, t_query: np.ndarray, max_gap: float = DEFAULT_MAX_POSE_GAP_S) -> tuple[np.ndarray, np.ndarray]:
        """Interpolated poses ``(m, 4, 4)`` at ``t_query (m,)`` between valid samples, and whether each is
        trustworthy ``(m,)``: bracketed by valid samples no more than ``max_gap`` apart (or within
        ``max_gap`` of the first/last one)."""
        t_query = np.atleast_1d(np.asarray(t_query, dtype=float))
        keep = self.valid
        t_ok, T_ok = self.t[keep], self.T_tracking_tracker[keep]
        if len(t_ok) == 0:
            return np.repeat(np.eye(4)[None], len(t_query), axis=0), np.zeros(len(t_query), bool)
        T = geometry.interpolate_poses(t_ok, T_ok, t_query)
        i = np.searchsorted(t_ok, t_query)
        before = t_ok[np.clip(i - 1, 0, len(t_ok) - 1)]
        after = t_ok[np.clip(i, 0, len(t_ok) - 1)]
        gap = np.where((i > 0) & (i < len(t_ok)), after - before, np.minimum(np.abs(t_query - before), np.abs(after - t_query)))
        exact = np.isin(t_query, t_ok)
        return T, exact | (gap <= max_gap)


class Session:
    """A session opened for reading. Pipelines see only this interface, whatever the folder's layout."""

    reference_poses: PoseStream | None = None   # a static reference tracker's stream (scanmap sessions)
    T_map_reference: np.ndarray | None = None   # (4, 4) set when the poses were taken relative to it (pipelines.reference)

    def __init__(self, path: Path, camera: CameraModel, frames: list[FrameRecord], poses: PoseStream,
                 T_tracker_camera: np.ndarray | None = None, tracking_frame: str = "lighthouse",
                 devices: dict | None = None, meta: dict | None = None, warnings: list[str] | None = None,
                 kind: str = "scanmap", depth_scale: float | None = None,
                 read_image: Callable[[Path], np.ndarray] | None = None) -> None:
        self.path = Path(path)
        self.camera = camera
        self.frames = frames
        self.poses = poses
        self.T_tracker_camera = np.eye(4) if T_tracker_camera is None else np.asarray(T_tracker_camera, dtype=float)
        self.tracking_frame = tracking_frame
        self.devices = devices or {}
        self.meta = meta or {}
        self.warnings = warnings or []
        self.kind = kind
        self.depth_scale = camera.depth_scale if depth_scale is None else depth_scale
        self._read_image = read_image or read_png
        self._by_index = {f.index: f for f in frames}
        self.frame_cache: FrameCache | None = None

    def __repr__(self) -> str:
        return f"Session({str(self.path)!r}, kind={self.kind}, frames={len(self.frames)}, poses={len(self.poses)})"

    @property
    def name(self) -> str:
        p = self.path.resolve()
        return p.parent.name if p.name == "session" else p.name

    def subset(self, records: list[FrameRecord]) -> "Session":
        """The same session (camera, poses, devices, reader) restricted to ``records``, in their order:
        what a stage sees when the reconstruction uses every n-th frame or the first m."""
        view = copy.copy(self)
        view.frames = list(records)
        view._by_index = {f.index: f for f in view.frames}
        return view

    def _file(self, rel: str) -> Path:
        p = Path(rel)
        return p if p.is_absolute() else self.path / p

    def cache_frames(self, max_bytes: int) -> "Session":
        """Keep decoded frames in memory, up to ``max_bytes`` (0: off), so that passes after the first
        over the same frames do not read and decode them again; returns self. Cached frames are
        read-only arrays shared by every caller."""
        self.frame_cache = FrameCache(max_bytes) if max_bytes > 0 else None
        return self

    def load_frame(self, which: FrameRecord | int) -> Frame:
        """Load one frame (a record or a frame index); raises :class:`SessionError` if it is unreadable."""
        if isinstance(which, (int, np.integer)):
            if int(which) not in self._by_index:
                raise SessionError(f"{self.name} has no frame {int(which)}")
            rec = self._by_index[int(which)]
        else:
            rec = which
        cache = self.frame_cache
        if cache is None:
            return self._decode(rec)
        key = (rec.index, rec.depth)
        frame = cache.get(key)
        if frame is None:
            frame = self._decode(rec)
            cache.put(key, frame, self.depth_scale)
        return frame

    def _decode(self, rec: FrameRecord) -> Frame:
        cam = self.camera
        raw = self._read_image(self._file(rec.depth))
        if raw.shape != (cam.height, cam.width) or raw.dtype != np.uint16:
            raise SessionError(f"frame {rec.index}: depth {rec.depth} is {raw.dtype} {raw.shape[::-1]}, expected uint16 {cam.width}x{cam.height}")
        depth_m = raw.astype(np.float32) * np.float32(self.depth_scale)
        amp = conf = None
        if rec.amplitude:
            amp = self._read_image(self._file(rec.amplitude))
            if amp.shape != raw.shape:
                raise SessionError(f"frame {rec.index}: amplitude {rec.amplitude} is {amp.shape[::-1]}, expected {cam.width}x{cam.height}")
            amp = amp.astype(np.uint16, copy=False)
        if rec.confidence:
            conf = self._read_image(self._file(rec.confidence))
            if conf.shape != raw.shape or conf.dtype != np.uint8:
                raise SessionError(f"frame {rec.index}: confidence {rec.confidence} is {conf.dtype} {conf.shape[::-1]}, expected uint8 {cam.width}x{cam.height}")
        return Frame(rec.index, rec.t, depth_m, amp, conf)

    def iter_frames(self, indices: Iterable[int] | None = None) -> Iterator[Frame]:
        """Yield frames in order, one at a time; an unreadable frame is warned about and skipped."""
        records = self.frames if indices is None else [self._by_index[i] for i in indices if i in self._by_index]
        for rec in records:
            try:
                yield self.load_frame(rec)
            except SessionError as exc:
                warn(f"{self.name}: skipped {exc}")

    def camera_poses_prior(self, max_gap: float = DEFAULT_MAX_POSE_GAP_S) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Frame times ``(m,)``, camera poses from the tracker alone ``T_tracking_camera (m, 4, 4)`` and
        their validity ``(m,)`` (valid samples within ``max_gap`` s, ``[poses] max_pose_gap_s``), one
        per frame record."""
        t = np.array([f.t for f in self.frames], dtype=float)
        T_tracking_tracker, valid = self.poses.at(t, max_gap)
        return t, T_tracking_tracker @ self.T_tracker_camera, valid


def read_png(path: Path) -> np.ndarray:
    """A single-channel PNG as stored (uint16 depth/amplitude, uint8 confidence); SessionError if the
    file is missing, unreadable or has several channels."""
    import cv2

    if not safeio.is_file(path):
        raise SessionError(f"{str(path)[:200]} is missing")
    safeio.check_png(path, safeio.MAX_IMAGE_BYTES, SessionError)   # before decoding: a 876 KB PNG can be 1.8 GB
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise SessionError(f"{path} is not a readable image")
    if img.ndim != 2:
        raise SessionError(f"{path} has {img.shape[2]} channels, expected one")
    return img
