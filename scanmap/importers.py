"""Readers of other RGB-D layouts, presented through the same :class:`~scanmap.session.Session`.

- TUM RGB-D: ``depth.txt`` (``timestamp filename``), ``groundtruth.txt`` (``timestamp tx ty tz qx qy
  qz qw``), ``depth/*.png`` (z-depth, factor 5000). Intrinsics come from ``camera.json`` /
  ``intrinsics.json`` in the folder or from the caller. The camera images of ``gray.txt`` (8-bit grey)
  or else ``rgb.txt`` (colour, turned grey) are the frames' amplitude images, each depth map taking
  the image nearest in time (within TUM_MAX_IMAGE_DT_S, as TUM's associate.py).
- Redwood / Open3D test data: ``trajectory.log`` (camera-to-world per frame), ``depth/*.png``
  (z-depth in mm) and ``camera_primesense.json`` (column-major intrinsic matrix).

Both are read in place. Their poses are camera poses, so the session's ``T_tracker_camera`` is the
identity and the "tracker" stream is the dataset's trajectory.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from scanmap import geometry
from scanmap.camera import CameraModel
from scanmap.errors import SessionError, warn
from scanmap.safeio import MAX_COORD_M, MAX_IMAGE_BYTES, check_png, is_file, read_json, read_text
from scanmap.session_base import FrameRecord, PoseStream, Session, read_png

TUM_DEPTH_FACTOR = 5000.0
TUM_MAX_IMAGE_DT_S = 0.02  # associate.py's default: a depth map without an image this near has no amplitude
REDWOOD_RATE_HZ = 30.0  # the log carries no times; frames were taken at the sensor's 30 Hz


def load_intrinsics_json(path: Path, width: int | None = None, height: int | None = None,
                         depth: str = "z", depth_scale: float = 0.001) -> CameraModel:
    """Intrinsics from a small JSON: either ``fx fy cx cy [width height distortion]`` keys or Open3D's
    ``intrinsic_matrix`` (column-major 3x3) with ``width``/``height``."""
    d = read_json(path, f"intrinsics {path}", expect=dict, error=SessionError)
    if "intrinsic_matrix" in d:
        try:
            K = np.asarray(d["intrinsic_matrix"], dtype=float).reshape(3, 3).T
        except (TypeError, ValueError, OverflowError):
            raise SessionError(f"{path}: intrinsic_matrix must be 9 numbers (column-major 3x3)") from None
        d = {**d, "fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2]}
    d.setdefault("width", width)
    d.setdefault("height", height)
    d.setdefault("depth", depth)
    d.setdefault("depth_scale", depth_scale)
    if d["width"] is None or d["height"] is None:
        raise SessionError(f"{path}: intrinsics need width and height")
    return CameraModel.from_dict(d)


def _read_table(path: Path, ncols: int) -> list[list[str]]:
    rows = []
    for lineno, line in enumerate(path.read_text(errors="replace").splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        cols = line.split()
        if len(cols) < ncols:
            warn(f"{path.name}:{lineno}: skipped a short line")
            continue
        rows.append(cols)
    return rows


def is_tum(path: Path) -> bool:
    return (path / "depth.txt").is_file()


def load_tum(path: Path, camera: CameraModel | None = None) -> Session:
    rows = _read_table(path / "depth.txt", 2)
    frames = []
    for i, (ts, rel) in enumerate((r[0], r[1]) for r in rows):
        try:
            t = float(ts)
        except ValueError:
            warn(f"depth.txt: skipped a line with time {ts!r}")
            continue
        if is_file(path / rel):
            frames.append(FrameRecord(i, t, rel))
    if len(frames) < len(rows):
        warn(f"{path.name}: {len(rows) - len(frames)} depth frames listed in depth.txt are missing or bad")
    if not frames:
        raise SessionError(f"{path} (TUM) has no usable depth frames")
    frames = _tum_images_as_amplitude(path, frames)
    if camera is None:
        for name in ("camera.json", "intrinsics.json"):
            if (path / name).is_file():
                h, w = read_png(path / frames[0].depth).shape
                camera = load_intrinsics_json(path / name, w, h, depth="z", depth_scale=1.0 / TUM_DEPTH_FACTOR)
                break
    if camera is None:
        raise SessionError(f"{path} (TUM) needs intrinsics: put camera.json beside depth.txt or pass --intrinsics")
    gt = path / "groundtruth.txt"
    poses = PoseStream(np.zeros(0), np.zeros((0, 4, 4)), np.zeros(0, bool))
    if gt.is_file():
        vals = []
        for cols in _read_table(gt, 8):
            try:
                vals.append([float(c) for c in cols[:8]])
            except ValueError:
                continue
        a = np.asarray(vals).reshape(-1, 8)
        finite = np.all(np.isfinite(a), axis=1)
        a = a[finite & (np.abs(a[:, 4:8]).max(axis=1) > 1e-6) & (np.abs(a[:, 1:4]).max(axis=1) <= MAX_COORD_M)]
        a = a[np.argsort(a[:, 0])]
        if len(a):      # T_from_pose7 normalises (scaled first: the plain norm of 1e155 overflows)
            poses = PoseStream(a[:, 0], geometry.T_from_pose7(a[:, 1:4], a[:, 4:8]), np.ones(len(a), bool))
    else:
        warn(f"{path.name}: no groundtruth.txt; frames have no poses")
    return Session(path, camera, frames, poses, np.eye(4), "tum_world", {}, {"import": "tum"},
                   kind="tum", depth_scale=camera.depth_scale, read_image=_read_png_grey)


def _read_png_grey(path: Path) -> np.ndarray:
    """A PNG as one channel: colour (TUM's rgb/) turned grey, anything else as stored."""
    import cv2
    if is_file(path):
        check_png(path, MAX_IMAGE_BYTES, SessionError)      # header first: no decoding a PNG bomb
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED) if is_file(path) else None
    if img is not None and img.ndim == 3:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
    return read_png(path)


def _tum_images_as_amplitude(path: Path, frames: list[FrameRecord]) -> list[FrameRecord]:
    """Frames with the nearest-in-time image of gray.txt (else rgb.txt) as amplitude; unchanged without either."""
    listing = next((path / n for n in ("gray.txt", "rgb.txt") if (path / n).is_file()), None)
    if listing is None:
        return frames
    t_img, rel_img = [], []
    for cols in _read_table(listing, 2):
        try:
            t = float(cols[0])
        except ValueError:
            continue
        if np.isfinite(t) and is_file(path / cols[1]):
            t_img.append(t)
            rel_img.append(cols[1])
    if not t_img:
        warn(f"{path.name}: {listing.name} lists no existing images; frames have no amplitude")
        return frames
    order = np.argsort(t_img)
    t_img = np.asarray(t_img)[order]
    rel_img = [rel_img[k] for k in order]
    t_depth = np.array([f.t for f in frames])
    k = np.clip(np.searchsorted(t_img, t_depth), 1, len(t_img) - 1) if len(t_img) > 1 else np.zeros(len(frames), int)
    if len(t_img) > 1:
        k = np.where(np.abs(t_img[k - 1] - t_depth) <= np.abs(t_img[k] - t_depth), k - 1, k)
    near = np.abs(t_img[k] - t_depth) <= TUM_MAX_IMAGE_DT_S
    if not near.all():
        warn(f"{path.name}: {int((~near).sum())} depth maps have no {listing.name} image within "
             f"{TUM_MAX_IMAGE_DT_S * 1000:.0f} ms; they have no amplitude")
    return [FrameRecord(f.index, f.t, f.depth, rel_img[kk] if ok else "", f.confidence)
            for f, kk, ok in zip(frames, k, near)]


def is_redwood(path: Path) -> bool:
    return (path / "trajectory.log").is_file() and (path / "depth").is_dir()


def read_trajectory_log(path: Path) -> np.ndarray:
    """Poses ``(n, 4, 4)`` of an Open3D/Redwood ``.log`` (a metadata line then four matrix rows each).
    A matrix that is not a rigid transform (rotation orthonormal within RIGID_TOL, last row 0 0 0 1,
    translation within MAX_COORD_M) is an error naming it: frames are matched to poses by their order,
    so a pose cannot be skipped."""
    lines = [ln.split() for ln in read_text(path, error=SessionError).splitlines() if ln.strip()]
    n = len(lines) // 5
    if n == 0 or len(lines) % 5:
        warn(f"{Path(path).name}: {len(lines) % 5} trailing lines ignored")
    rows = [lines[5 * i + 1 + r] for i in range(n) for r in range(4)]
    if any(len(r) != 4 for r in rows):
        raise SessionError(f"{path} is not a trajectory log (metadata line then 4 rows of 4 numbers)")
    try:
        T = np.array(rows, dtype=float).reshape(-1, 4, 4)
    except ValueError:
        raise SessionError(f"{path} is not a trajectory log (metadata line then 4 rows of 4 numbers)") from None
    bad = ~_is_rigid(T)
    if bad.any():
        i = int(np.argmax(bad))
        raise SessionError(f"{path}: pose {i} (after the line '{' '.join(lines[5 * i])[:40]}') is not a rigid "
                           f"transform (orthonormal rotation, last row 0 0 0 1, translation within {MAX_COORD_M:g} m)")
    return T


RIGID_TOL = 1e-3    # |R^T R - I| of a rotation written with 6 or more digits is ~1e-6


def _is_rigid(T: np.ndarray) -> np.ndarray:
    """``(n,) bool`` over poses ``(n, 4, 4)``: a rotation (orthonormal, det +1), last row 0 0 0 1 and a
    translation within MAX_COORD_M; NaN and inf fail every comparison."""
    R = T[:, :3, :3]
    with np.errstate(all="ignore"):
        ok = np.abs(T[:, :3, 3]).max(axis=1) <= MAX_COORD_M
        ok &= np.all(np.abs(T[:, 3] - [0, 0, 0, 1]) <= RIGID_TOL, axis=1)
        ok &= np.all(np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(3)) <= RIGID_TOL, axis=(1, 2))
        ok &= np.linalg.det(R) > 0
    return ok


def load_redwood(path: Path, camera: CameraModel | None = None) -> Session:
    depth_files = sorted((path / "depth").glob("*.png"))
    T_world_camera = read_trajectory_log(path / "trajectory.log")
    if camera is None:
        cam_json = next((p for p in (path / "camera_primesense.json", path / "camera.json") if p.is_file()), None)
        if cam_json is None:
            raise SessionError(f"{path} (Redwood) needs camera_primesense.json or --intrinsics")
        camera = load_intrinsics_json(cam_json, depth="z", depth_scale=0.001)
    n = min(len(depth_files), len(T_world_camera))
    if len(depth_files) != len(T_world_camera):
        warn(f"{path.name}: {len(depth_files)} depth frames but {len(T_world_camera)} poses; using {n}")
    if n == 0:
        raise SessionError(f"{path} (Redwood) has no usable frames")
    t = np.arange(n) / REDWOOD_RATE_HZ
    frames = [FrameRecord(i, float(t[i]), str(depth_files[i].relative_to(path))) for i in range(n)]
    poses = PoseStream(t, T_world_camera[:n], np.ones(n, bool))
    return Session(path, camera, frames, poses, np.eye(4), "redwood_world", {}, {"import": "redwood"},
                   kind="redwood", depth_scale=camera.depth_scale)


# (kind, detect, load), tried in order by scanmap.session.open_session
IMPORTERS = [("tum", is_tum, load_tum), ("redwood", is_redwood, load_redwood)]
