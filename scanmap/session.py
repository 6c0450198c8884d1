"""The on-disk session format (version 1): the contract between devices and pipelines.

A session is a directory (see ``docs/session-format.md``)::

    session.json    format, version, camera, T_tracker_camera, tracking_frame, devices, ...
    frames.csv      index,t,depth,amplitude,confidence
    poses.csv       t,tx,ty,tz,qx,qy,qz,qw,valid      (raw tracker stream)
    poses_reference.csv                              (optional: a static reference tracker, same layout)
    depth/NNNNNN.png  amplitude/NNNNNN.png  confidence/NNNNNN.png

Readers are tolerant of what a crash or a bad device leaves (a truncated last line, a missing frame
file, a NaN pose: warned and skipped) and strict about what makes a session unusable (a wrong format
or version, no ``session.json``, no usable frames: :class:`SessionError`). Unknown fields are ignored.

The reading interface every format shares (:class:`Session`, :class:`Frame`, :class:`FrameRecord`,
:class:`PoseStream`, :func:`read_png`) is defined in :mod:`scanmap.session_base` and importable from
here too; :func:`open_session` picks the format: this folder, or one of :mod:`scanmap.importers`.
"""
from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from scanmap import geometry, importers, safeio
from scanmap.camera import CameraModel
from scanmap.errors import SessionError, warn
# the reading interface lives in session_base (shared with the importers); it is this module's too
from scanmap.session_base import (DEFAULT_MAX_POSE_GAP_S, Frame, FrameRecord, PoseStream, Session,  # noqa: F401
                                  read_png)

FORMAT_NAME = "scanmap-session"
FORMAT_VERSION = 1
FRAMES_HEADER = "index,t,depth,amplitude,confidence"
POSES_HEADER = "t,tx,ty,tz,qx,qy,qz,qw,valid"
REFERENCE_POSES = "poses_reference.csv"     # the optional static reference tracker (issue 20)


# --------------------------------------------------------------------------------------------- reading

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
        if not safeio.is_file(session_dir / cols[2]):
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
    session = Session(path, camera, frames, poses, T_tracker_camera, str(meta.get("tracking_frame", "lighthouse")),
                      devices, meta, msgs, kind="scanmap")
    session.reference_poses = _read_reference(path, meta)
    return session


def _read_reference(path: Path, meta: dict) -> PoseStream | None:
    """The reference tracker's stream (``poses_reference.csv``), None when the session has none; an
    unreadable one is warned about and ignored (the camera's stream still makes a map)."""
    if not (path / REFERENCE_POSES).exists():
        if isinstance(meta.get("reference"), dict):
            warn(f"{path.name}: session.json names a reference tracker but {REFERENCE_POSES} is missing")
        return None
    try:
        return read_poses_csv(path / REFERENCE_POSES)
    except SessionError as exc:
        warn(f"{path.name}: reference tracker ignored: {exc}")
        return None


def open_session(path: str | Path, camera: CameraModel | None = None) -> Session:
    """Open a scanmap session directory, a TUM RGB-D folder or a Redwood folder.

    ``camera`` gives the intrinsics of an imported folder that does not carry them (TUM).
    Raises :class:`SessionError` with a one-line message when the folder is unusable.
    """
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
        self._reference_f = self._open_csv(REFERENCE_POSES, POSES_HEADER) if (self.path / REFERENCE_POSES).exists() else None
        self.reference_poses_written = 0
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
        self.poses_written += self._append_poses(self._poses_f, t, T_tracking_tracker, valid)

    def add_reference_poses(self, t: np.ndarray, T_tracking_reference: np.ndarray, valid: np.ndarray,
                            serial: str | None = None) -> None:
        """Append samples of the static reference tracker to ``poses_reference.csv`` (created on the
        first call; ``serial`` is recorded in ``session.json`` as ``reference.serial``)."""
        if self._reference_f is None:
            self._reference_f = self._open_csv(REFERENCE_POSES, POSES_HEADER)
            ref = dict(self.meta.get("reference") or {}, poses=REFERENCE_POSES)
            if serial is not None:
                ref["serial"] = str(serial)
            self.update_meta(reference=ref)
        self.reference_poses_written += self._append_poses(self._reference_f, t, T_tracking_reference, valid)

    def _append_poses(self, f, t: np.ndarray, T_tracking_tracker: np.ndarray, valid: np.ndarray) -> int:
        T = np.array(T_tracking_tracker, dtype=float).reshape(-1, 4, 4)
        valid = np.array(valid, dtype=bool).reshape(-1)
        bad = ~np.all(np.isfinite(T.reshape(len(T), -1)), axis=1)
        if bad.any():
            T[bad] = np.eye(4)
            valid[bad] = False
        f.write(format_pose_rows(t, T, valid))
        now = time.monotonic()
        if now - self._last_flush >= self._flush_interval:
            for g in self._files():
                g.flush()
            self._last_flush = now
        self._maybe_sync()
        return len(T)

    def _files(self) -> list:
        return [f for f in (self._frames_f, self._poses_f, self._reference_f) if f is not None]

    def update_meta(self, **fields) -> None:
        """Merge fields into ``session.json`` (rewritten atomically), e.g. devices or latencies."""
        self.meta.update(fields)
        _atomic_write(self.path / "session.json", json.dumps(self.meta, indent=2))

    def _maybe_sync(self) -> None:
        now = time.monotonic()
        if now - self._last_sync >= 1.0:
            self.flush(sync=True)

    def flush(self, sync: bool = False) -> None:
        for f in self._files():
            f.flush()
            if sync:
                os.fsync(f.fileno())
        self._last_flush = self._last_sync = time.monotonic()

    def close(self) -> None:
        if self._closed:
            return
        self.flush(sync=True)
        for f in self._files():
            f.close()
        self._closed = True

    def __enter__(self) -> "SessionWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
