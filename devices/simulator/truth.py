"""The truth folder of a simulated scan (docs/truth-format.md): writers used by the simulator, readers
used by the evaluator. Also TUM trajectory I/O (``t tx ty tz qx qy qz qw``, one pose per line)."""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from scanmap import geometry
from scanmap.errors import ScanmapError

TRUTH_FORMAT = "scanmap-truth"
TRUTH_VERSION = 1


def dumps_compact(obj) -> str:
    """JSON with indentation, but lists of numbers on one line (4x4 matrices stay readable)."""
    import re

    text = json.dumps(obj, indent=1)
    return re.sub(r"\[\s*(-?[\d.eE+-]+(?:,\s*-?[\d.eE+-]+)*)\s*\]",
                  lambda m: "[" + ", ".join(v.strip() for v in m.group(1).split(",")) + "]", text)


def format_tum(t: np.ndarray, T: np.ndarray, header: str = "") -> str:
    pos, q = geometry.pose7_from_T(np.asarray(T).reshape(-1, 4, 4))
    lines = [f"# {header}"] if header else []
    lines += [f"{ti:.6f} {p[0]:.6f} {p[1]:.6f} {p[2]:.6f} {qi[0]:.8f} {qi[1]:.8f} {qi[2]:.8f} {qi[3]:.8f}"
              for ti, p, qi in zip(np.atleast_1d(t), pos, q)]
    return "\n".join(lines) + "\n"


def write_tum(path: str | Path, t: np.ndarray, T: np.ndarray, header: str = "") -> None:
    Path(path).write_text(format_tum(t, T, header))


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """TUM trajectory -> (t (n,), T (n,4,4)). Comment lines (#) and blank lines are skipped; a line
    with the wrong number of fields or non-finite values is an error naming the line."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ScanmapError(f"cannot read {path}: {exc.strerror}") from None
    rows = []
    for no, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.replace(",", " ").split()
        try:
            vals = [float(v) for v in parts]
        except ValueError:
            raise ScanmapError(f"{path}:{no}: not a TUM pose line: {s[:60]!r}") from None
        if len(vals) != 8 or not np.all(np.isfinite(vals)):
            raise ScanmapError(f"{path}:{no}: expected 8 finite numbers (t tx ty tz qx qy qz qw), got {s[:60]!r}")
        q = np.array(vals[4:8])
        if abs(np.linalg.norm(q) - 1) > 0.01:
            raise ScanmapError(f"{path}:{no}: quaternion {q.tolist()} is not unit length")
        rows.append(vals)
    if not rows:
        return np.zeros(0), np.zeros((0, 4, 4))
    a = np.array(rows)
    return a[:, 0], geometry.T_from_pose7(a[:, 1:4], a[:, 4:8])


def write_labelled_ply(path: str | Path, points: np.ndarray, labels: np.ndarray) -> None:
    """Binary little-endian PLY with float x y z and int label per vertex."""
    rec = np.empty(len(points), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("label", "<i4")])
    rec["x"], rec["y"], rec["z"] = points[:, 0], points[:, 1], points[:, 2]
    rec["label"] = labels
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"element vertex {len(points)}\nproperty float x\nproperty float y\nproperty float z\n"
              "property int label\nend_header\n")
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(rec.tobytes())


def read_labelled_ply(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read what write_labelled_ply wrote -> points (n,3) float64, labels (n,) int."""
    path = Path(path)
    data = path.read_bytes()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply") or end < 0:
        raise ScanmapError(f"{path} is not a PLY file")
    header = data[:end].decode("ascii", "replace").splitlines()
    n = next((int(h.split()[2]) for h in header if h.startswith("element vertex")), None)
    if n is None or "format binary_little_endian 1.0" not in header:
        raise ScanmapError(f"{path}: expected a binary little-endian PLY with a vertex element")
    dt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("label", "<i4")])
    body = data[end + len(b"end_header\n"):]
    if len(body) < n * dt.itemsize:
        raise ScanmapError(f"{path} is truncated: {len(body)} bytes for {n} vertices")
    rec = np.frombuffer(body, dtype=dt, count=n)
    return np.c_[rec["x"], rec["y"], rec["z"]].astype(np.float64), rec["label"].astype(np.int64)


@dataclass
class Truth:
    path: Path
    meta: dict
    t: np.ndarray                 # (m,) frame timestamps (as stored in the session)
    T_world_camera: np.ndarray    # (m,4,4)
    samples: np.ndarray           # (n,3) observed surface samples
    labels: np.ndarray            # (n,) 0 floor, >0 obstacle id
    obstacles: list               # list[devices.simulator.scene.Obstacle]
    obstacle_kinds: dict          # id -> kind ("box", "table", "pedestal", "wall")

    @property
    def session_path(self) -> Path:
        return (self.path / self.meta.get("session", "../session")).resolve()

    @property
    def mesh_path(self) -> Path:
        return self.path / self.meta.get("files", {}).get("mesh", "scene.ply")


def load_truth(path: str | Path) -> Truth:
    """Read a truth folder (or its truth.json); raises ScanmapError (one line) if it is not one."""
    from devices.simulator.scene import Obstacle

    path = Path(path)
    if path.name == "truth.json":
        path = path.parent
    mf = path / "truth.json"
    if not mf.exists():
        raise ScanmapError(f"{path} is not a truth folder (no truth.json)")
    try:
        meta = json.loads(mf.read_text())
    except json.JSONDecodeError as exc:
        raise ScanmapError(f"{mf} is not valid JSON: {exc}") from None
    if meta.get("format") != TRUTH_FORMAT or meta.get("version") != TRUTH_VERSION:
        raise ScanmapError(f"{mf}: format {meta.get('format')!r} version {meta.get('version')!r} is not "
                           f"{TRUTH_FORMAT!r} version {TRUTH_VERSION}")
    files = meta.get("files", {})
    t, T = read_tum(path / files.get("camera_poses", "camera_poses.txt"))
    pts, labs = read_labelled_ply(path / files.get("surface_samples", "surface_samples.ply"))
    try:
        ob = json.loads((path / files.get("obstacles", "obstacles.json")).read_text())
        obstacles = [Obstacle.from_dict(o) for o in ob["obstacles"]]
    except (OSError, json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        raise ScanmapError(f"{path}: cannot read the true obstacles: {exc}") from None
    return Truth(path, meta, t, T, pts, labs, obstacles, {o.id: o.kind for o in obstacles})
