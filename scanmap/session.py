"""The on-disk session format (version 1): the contract between devices and pipelines.

A session is a directory (see ``docs/session-format.md``)::

    session.json    format, version, camera, T_tracker_camera, tracking_frame, devices, ...
    frames.csv      index,t,depth,amplitude,confidence
    poses.csv       t,tx,ty,tz,qx,qy,qz,qw,valid      (raw tracker stream)
    depth/NNNNNN.png  amplitude/NNNNNN.png  confidence/NNNNNN.png

Readers are tolerant of what a crash or a bad device leaves (a truncated last line, a missing frame
file, a NaN pose: warned and skipped) and strict about what makes a session unusable (a wrong format
or version, no ``session.json``, no usable frames: :class:`SessionError`). Unknown fields are ignored.
"""
from __future__ import annotations

import copy
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Iterator

import numpy as np

from scanmap import geometry, safeio
from scanmap.camera import CameraModel
from scanmap.errors import SessionError, warn

FORMAT_NAME = "scanmap-session"
FORMAT_VERSION = 1
FRAMES_HEADER = "index,t,depth,amplitude,confidence"
POSES_HEADER = "t,tx,ty,tz,qx,qy,qz,qw,valid"
# A pose query farther than this from the nearest valid samples has no trustworthy pose.
MAX_POSE_GAP_S = 0.1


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

    def at(self, t_query: np.ndarray, max_gap: float = MAX_POSE_GAP_S) -> tuple[np.ndarray, np.ndarray]:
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
        self._read_image = read_image or _read_png
        self._by_index = {f.index: f for f in frames}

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

    def load_frame(self, which: FrameRecord | int) -> Frame:
        """Load one frame (a record or a frame index); raises :class:`SessionError` if it is unreadable."""
        if isinstance(which, (int, np.integer)):
            if int(which) not in self._by_index:
                raise SessionError(f"{self.name} has no frame {int(which)}")
            rec = self._by_index[int(which)]
        else:
            rec = which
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

    def camera_poses_prior(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Frame times ``(m,)``, camera poses from the tracker alone ``T_tracking_camera (m, 4, 4)`` and
        their validity ``(m,)``, one per frame record."""
        t = np.array([f.t for f in self.frames], dtype=float)
        T_tracking_tracker, valid = self.poses.at(t)
        return t, T_tracking_tracker @ self.T_tracker_camera, valid


# --------------------------------------------------------------------------------------------- reading

def _read_png(path: Path) -> np.ndarray:
    import cv2

    if not path.is_file():
        raise SessionError(f"{path} is missing")
    safeio.check_png(path, safeio.MAX_IMAGE_BYTES, SessionError)   # before decoding: a 876 KB PNG can be 1.8 GB
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise SessionError(f"{path} is not a readable image")
    if img.ndim != 2:
        raise SessionError(f"{path} has {img.shape[2]} channels, expected one")
    return img


def _parse_T(value, what: str) -> np.ndarray:
    try:
        T = np.asarray(value, dtype=float)
    except (TypeError, ValueError, OverflowError):
        raise SessionError(f"{what} is not a 4x4 matrix of numbers") from None
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise SessionError(f"{what} must be a finite 4x4 matrix, got shape {T.shape}")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0 or not np.allclose(T[3], [0, 0, 0, 1]):
        raise SessionError(f"{what} is not a rigid transform")
    return T


def _csv_rows(path: Path, header: str) -> Iterator[tuple[int, list[str]]]:
    """Data rows of a CSV written by :class:`SessionWriter`; a truncated last line is warned and dropped."""
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except FileNotFoundError:
        raise SessionError(f"{path} is missing") from None
    except OSError as exc:          # a directory, a symlink loop, unreadable
        raise SessionError(f"cannot read {path}: {exc.strerror or exc}") from None
    lines = text.split("\n")
    if not lines or lines[0].strip() != header:
        raise SessionError(f"{path.name}: header must be {header!r}, got {lines[0].strip()[:60]!r}")
    complete = text.endswith("\n")
    ncols = header.count(",") + 1
    for lineno, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        cols = line.rstrip("\r").split(",")
        if lineno == len(lines) and not complete:
            warn(f"{path.name}: dropped truncated last line {lineno}")
            continue
        if len(cols) != ncols:
            warn(f"{path.name}:{lineno}: skipped a row with {len(cols)} columns instead of {ncols}")
            continue
        yield lineno, cols


def parse_poses_csv_text(rows: Iterable[tuple[int, list[str]]], name: str = "poses.csv") -> PoseStream:
    t, p, q, v = [], [], [], []
    bad = 0
    for lineno, cols in rows:
        try:
            vals = [float(c) for c in cols]
        except ValueError:
            bad += 1
            continue
        if not all(math.isfinite(x) for x in vals) or vals[8] not in (0.0, 1.0):
            bad += 1
            continue
        # scale before the norm: components of 1e155 would overflow it to inf and normalise to zero
        qs = max(abs(x) for x in vals[4:8])
        qn = qs * math.sqrt(sum((x / qs) ** 2 for x in vals[4:8])) if qs > 0 else 0.0
        if qn < 1e-6 or max(abs(x) for x in vals[1:4]) > safeio.MAX_COORD_M:
            bad += 1
            continue
        t.append(vals[0]); p.append(vals[1:4]); q.append([x / qn for x in vals[4:8]]); v.append(vals[8] > 0.5)
    if bad:
        warn(f"{name}: skipped {bad} pose rows with non-numeric, NaN or degenerate values")
    if not t:
        return PoseStream(np.zeros(0), np.zeros((0, 4, 4)), np.zeros(0, bool))
    t = np.asarray(t)
    order = np.argsort(t, kind="stable")
    if np.any(np.diff(t) < 0):
        warn(f"{name}: pose times go backwards; sorted them")
    t = t[order]
    keep = np.concatenate([[True], np.diff(t) > 0])
    if not keep.all():
        warn(f"{name}: dropped {int((~keep).sum())} pose rows with repeated times")
    order = order[keep]
    return PoseStream(t[keep], geometry.T_from_pose7(np.asarray(p)[order], np.asarray(q)[order]), np.asarray(v)[order])


def read_poses_csv(path: str | Path) -> PoseStream:
    """Read a ``poses.csv`` (tolerant: bad rows are warned about and skipped)."""
    path = Path(path)
    return parse_poses_csv_text(_csv_rows(path, POSES_HEADER), path.name)


def format_pose_rows(t: np.ndarray, T_tracking_tracker: np.ndarray, valid: np.ndarray) -> str:
    """``poses.csv`` rows (no header) for ``t (n,)``, ``T (n, 4, 4)``, ``valid (n,)``."""
    t = np.atleast_1d(np.asarray(t, dtype=float))
    if len(t) == 0:
        return ""
    pos, q = geometry.pose7_from_T(np.asarray(T_tracking_tracker).reshape(-1, 4, 4))
    valid = np.atleast_1d(np.asarray(valid, dtype=bool))
    table = np.column_stack([t, pos, q])
    return "".join(
        f"{r[0]:.6f},{r[1]:.6f},{r[2]:.6f},{r[3]:.6f},{r[4]:.8f},{r[5]:.8f},{r[6]:.8f},{r[7]:.8f},{int(ok)}\n"
        for r, ok in zip(table, valid)
    )


def format_poses_csv(stream: PoseStream) -> str:
    """The whole ``poses.csv`` text of a stream."""
    return POSES_HEADER + "\n" + format_pose_rows(stream.t, stream.T_tracking_tracker, stream.valid)


def write_poses_csv(path: str | Path, stream: PoseStream) -> None:
    """Write a ``poses.csv`` atomically."""
    _atomic_write(Path(path), format_poses_csv(stream))


def _read_frames_csv(session_dir: Path) -> tuple[list[FrameRecord], list[str]]:
    frames: list[FrameRecord] = []
    seen: set[int] = set()
    missing = 0
    for lineno, cols in _csv_rows(session_dir / "frames.csv", FRAMES_HEADER):
        try:
            index, t = int(cols[0]), float(cols[1])
        except ValueError:
            warn(f"frames.csv:{lineno}: skipped a row with a bad index or time: {','.join(cols)[:60]!r}")
            continue
        if not math.isfinite(t) or index in seen or not cols[2]:
            warn(f"frames.csv:{lineno}: skipped frame {index} (bad time, repeated index or no depth)")
            continue
        if not (session_dir / cols[2]).is_file():
            missing += 1
            continue
        seen.add(index)
        frames.append(FrameRecord(index, t, cols[2], cols[3], cols[4] or None))
    msgs = []
    if missing:
        msgs.append(f"skipped {missing} frames whose depth file is missing")
        warn(f"{session_dir.name}: {msgs[-1]}")
    frames.sort(key=lambda f: f.t)
    return frames, msgs


def load_session_dir(path: Path) -> Session:
    meta_path = path / "session.json"
    if not meta_path.exists() and not meta_path.is_symlink():
        raise SessionError(f"{path} has no session.json (not a scanmap session)")
    meta = safeio.read_json(meta_path, str(meta_path), expect=None, error=SessionError)
    if not isinstance(meta, dict) or meta.get("format") != FORMAT_NAME:
        raise SessionError(f"{meta_path}: format is {meta.get('format') if isinstance(meta, dict) else None!r}, expected {FORMAT_NAME!r}")
    if meta.get("version") != FORMAT_VERSION:
        raise SessionError(f"{meta_path}: version {meta.get('version')!r} is not supported (this scanmap reads version {FORMAT_VERSION})")
    if not isinstance(meta.get("camera"), dict):
        raise SessionError(f"{meta_path} has no camera object")
    camera = CameraModel.from_dict(meta["camera"])
    T_tracker_camera = _parse_T(meta.get("T_tracker_camera", np.eye(4).tolist()), f"{meta_path.name}: T_tracker_camera")
    frames, msgs = _read_frames_csv(path)
    if not frames:
        raise SessionError(f"{path} has no usable frames")
    poses = read_poses_csv(path / "poses.csv") if (path / "poses.csv").exists() else None
    if poses is None:
        warn(f"{path.name}: no poses.csv; frames have no tracker poses")
        poses = PoseStream(np.zeros(0), np.zeros((0, 4, 4)), np.zeros(0, bool))
    devices = meta.get("devices") or {}
    if not isinstance(devices, dict):
        raise SessionError(f"{meta_path}: devices must be an object, got {type(devices).__name__}")
    return Session(path, camera, frames, poses, T_tracker_camera, str(meta.get("tracking_frame", "lighthouse")),
                   devices, meta, msgs, kind="scanmap")


def open_session(path: str | Path, camera: CameraModel | None = None) -> Session:
    """Open a scanmap session directory, a TUM RGB-D folder or a Redwood folder.

    ``camera`` gives the intrinsics of an imported folder that does not carry them (TUM).
    Raises :class:`SessionError` with a one-line message when the folder is unusable.
    """
    from scanmap import importers

    path = Path(path)
    if not path.exists():
        raise SessionError(f"{path} does not exist")
    if not path.is_dir():
        raise SessionError(f"{path} is not a directory")
    if (path / "session.json").exists():
        return load_session_dir(path)
    if (path / "session" / "session.json").exists():
        return load_session_dir(path / "session")
    for kind, detect, load in importers.IMPORTERS:
        if detect(path):
            return load(path, camera)
    raise SessionError(f"{path} is not a scanmap session (no session.json), nor a TUM or Redwood folder")


# --------------------------------------------------------------------------------------------- writing

def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


class SessionWriter:
    """Writes a session as it is recorded, so that a process killed at any moment leaves a session that
    loads and has lost at most the last second.

    Order of operations is what makes it crash-safe: ``session.json`` is complete before any data; a
    frame's images are written to temporary names and renamed before its ``frames.csv`` row is appended;
    CSV rows are only ever appended, flushed at least every ``flush_interval`` seconds and fsynced about
    once a second. A reader drops a half-written last line.
    """

    def __init__(self, path: str | Path, camera: CameraModel, T_tracker_camera: np.ndarray | None = None,
                 tracking_frame: str = "lighthouse", devices: dict | None = None, extra: dict | None = None,
                 append: bool = False, flush_interval: float = 0.2, png_compression: int = 1) -> None:
        self.path = Path(path)
        self.camera = camera
        self._png = png_compression
        self._flush_interval = flush_interval
        if self.path.exists() and (self.path / "frames.csv").exists() and not append:
            raise SessionError(f"{self.path} already holds a session; choose another output folder")
        for sub in ("depth", "amplitude", "confidence"):
            (self.path / sub).mkdir(parents=True, exist_ok=True)
        T = np.eye(4) if T_tracker_camera is None else _parse_T(np.asarray(T_tracker_camera).tolist(), "T_tracker_camera")
        self.meta = {
            "format": FORMAT_NAME, "version": FORMAT_VERSION, "camera": camera.to_dict(),
            "T_tracker_camera": T.tolist(), "tracking_frame": tracking_frame, "devices": devices or {},
            "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        }
        self.meta.update(extra or {})
        self.next_index = 0
        if append and (self.path / "session.json").exists():
            old = json.loads((self.path / "session.json").read_text())
            self.meta = {**old, **{k: v for k, v in self.meta.items() if k in ("devices",) and v}}
            frames, _ = _read_frames_csv(self.path) if (self.path / "frames.csv").exists() else ([], [])
            self.next_index = max((f.index for f in frames), default=-1) + 1
        _atomic_write(self.path / "session.json", json.dumps(self.meta, indent=2))
        self._frames_f = self._open_csv("frames.csv", FRAMES_HEADER)
        self._poses_f = self._open_csv("poses.csv", POSES_HEADER)
        self._last_flush = self._last_sync = time.monotonic()
        self.frames_written = 0
        self.poses_written = 0
        self.bytes_written = 0
        self._closed = False

    def _open_csv(self, name: str, header: str):
        p = self.path / name
        fresh = not p.exists() or p.stat().st_size == 0
        if not fresh:
            with open(p, "rb") as f:
                f.seek(-1, os.SEEK_END)
                if f.read(1) != b"\n":
                    # a crash left half a row: end it so that appended rows stay parseable
                    with open(p, "a", encoding="utf-8") as g:
                        g.write("\n")
        f = open(p, "a", encoding="utf-8")
        if fresh:
            f.write(header + "\n")
            f.flush()
        return f

    def _write_png(self, rel: str, img: np.ndarray) -> None:
        import cv2

        ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, self._png])
        if not ok:
            raise SessionError(f"could not encode {rel}")
        dst = self.path / rel
        tmp = dst.with_name(dst.name + ".tmp")
        with open(tmp, "wb") as f:
            f.write(buf.tobytes())
        os.replace(tmp, dst)
        self.bytes_written += len(buf)

    def add_frame(self, t: float, depth_raw: np.ndarray, amplitude: np.ndarray | None = None,
                  confidence: np.ndarray | None = None) -> int:
        """Store a frame taken at host time ``t`` (s); ``depth_raw (H, W) uint16`` in ``depth_scale``
        units, 0 = invalid. Returns its index."""
        cam = self.camera
        if depth_raw.shape != (cam.height, cam.width) or depth_raw.dtype != np.uint16:
            raise SessionError(f"depth frame is {depth_raw.dtype} {depth_raw.shape[::-1]}, expected uint16 {cam.width}x{cam.height}")
        i = self.next_index
        name = f"{i:06d}.png"
        self._write_png(f"depth/{name}", depth_raw)
        amp = conf = ""
        if amplitude is not None:
            amp = f"amplitude/{name}"
            self._write_png(amp, np.asarray(amplitude).astype(np.uint16, copy=False))
        if confidence is not None:
            conf = f"confidence/{name}"
            self._write_png(conf, np.asarray(confidence).astype(np.uint8, copy=False))
        self._frames_f.write(f"{i},{t:.6f},depth/{name},{amp},{conf}\n")
        self._frames_f.flush()
        self.next_index += 1
        self.frames_written += 1
        self._maybe_sync()
        return i

    def add_pose(self, t: float, T_tracking_tracker: np.ndarray, valid: bool) -> None:
        """Append one tracker sample (pose of the tracker in the tracking frame)."""
        self.add_poses(np.array([t]), np.asarray(T_tracking_tracker)[None], np.array([valid]))

    def add_poses(self, t: np.ndarray, T_tracking_tracker: np.ndarray, valid: np.ndarray) -> None:
        """Append tracker samples ``t (n,)``, ``T (n, 4, 4)``, ``valid (n,)``; non-finite poses are
        written as invalid identity rows so the stream keeps its timing."""
        T = np.array(T_tracking_tracker, dtype=float).reshape(-1, 4, 4)
        valid = np.array(valid, dtype=bool).reshape(-1)
        bad = ~np.all(np.isfinite(T.reshape(len(T), -1)), axis=1)
        if bad.any():
            T[bad] = np.eye(4)
            valid[bad] = False
        self._poses_f.write(format_pose_rows(t, T, valid))
        self.poses_written += len(T)
        now = time.monotonic()
        if now - self._last_flush >= self._flush_interval:
            self._poses_f.flush()
            self._last_flush = now
        self._maybe_sync()

    def update_meta(self, **fields) -> None:
        """Merge fields into ``session.json`` (rewritten atomically), e.g. devices or latencies."""
        self.meta.update(fields)
        _atomic_write(self.path / "session.json", json.dumps(self.meta, indent=2))

    def _maybe_sync(self) -> None:
        now = time.monotonic()
        if now - self._last_sync >= 1.0:
            self.flush(sync=True)

    def flush(self, sync: bool = False) -> None:
        for f in (self._frames_f, self._poses_f):
            f.flush()
            if sync:
                os.fsync(f.fileno())
        self._last_flush = self._last_sync = time.monotonic()

    def close(self) -> None:
        if self._closed:
            return
        self.flush(sync=True)
        self._frames_f.close()
        self._poses_f.close()
        self._closed = True

    def __enter__(self) -> "SessionWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
