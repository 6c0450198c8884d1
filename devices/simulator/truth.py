"""The truth folder of a simulated scan (docs/truth-format.md): writers used by the simulator, readers
used by the evaluator. Trajectories are TUM files (:mod:`scanmap.trajectory`)."""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from scanmap import geometry
from scanmap.errors import ScanmapError
from scanmap.safeio import MAX_COORD_M, finite_float, is_file, read_bytes, read_json
from scanmap.trajectory import read_tum

TRUTH_FORMAT = "scanmap-truth"
TRUTH_VERSION = 1


def dumps_compact(obj) -> str:
    """JSON with indentation, but lists of numbers on one line (4x4 matrices stay readable)."""
    import re

    text = json.dumps(obj, indent=1)
    return re.sub(r"\[\s*(-?[\d.eE+-]+(?:,\s*-?[\d.eE+-]+)*)\s*\]",
                  lambda m: "[" + ", ".join(v.strip() for v in m.group(1).split(",")) + "]", text)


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
    data = read_bytes(path, max_bytes=1 << 31)
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply") or end < 0:
        raise ScanmapError(f"{path} is not a PLY file")
    header = data[:end].decode("ascii", "replace").splitlines()
    counts = [h.split()[2:3] for h in header if h.startswith("element vertex")]
    n = int(counts[0][0]) if counts and counts[0] and counts[0][0].isdigit() else None
    if n is None or "format binary_little_endian 1.0" not in header:
        raise ScanmapError(f"{path}: expected a binary little-endian PLY with a vertex element")
    dt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("label", "<i4")])
    body = data[end + len(b"end_header\n"):]
    if len(body) < n * dt.itemsize:
        raise ScanmapError(f"{path} is truncated: {len(body)} bytes for {n} vertices")
    rec = np.frombuffer(body, dtype=dt, count=n)
    with np.errstate(invalid="ignore"):      # NaN vertices are refused just below
        pts = np.c_[rec["x"], rec["y"], rec["z"]].astype(np.float64)
        if not np.all(np.abs(pts) <= MAX_COORD_M):
            raise ScanmapError(f"{path}: a vertex is not finite or beyond {MAX_COORD_M:g} m")
    return pts, rec["label"].astype(np.int64)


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
    faults: list | None = None    # fault events (dicts of faults.json), None if absent

    def frame_segments(self) -> dict[str, np.ndarray]:
        """Masks over the truth frames by tracker condition at exposure: "clean" (no fault, no bias yet),
        "jump", "frozen", "loss" (during the event), "after_loss" (biased frame, no other event)."""
        if self.faults is None:
            return {}
        t = self.t - float(self.meta.get("settings", {}).get("latency_ms", 0.0)) / 1000.0
        seg = {k: np.zeros(len(t), bool) for k in ("jump", "frozen", "loss")}
        family = {"jump": "jump", "step": "jump", "outlier": "jump", "frozen": "frozen", "hold": "frozen",
                  "imu": "frozen", "loss": "loss"}
        for e in self.faults:
            if e["type"] in family:
                seg[family[e["type"]]] |= (t >= e["t_start"]) & (t < e["t_end"])
        any_event = seg["jump"] | seg["frozen"] | seg["loss"]
        first_regain = min((e["t_end"] for e in self.faults if e["type"] == "loss"), default=np.inf)
        seg["after_loss"] = (t >= first_regain) & ~any_event
        seg["clean"] = (t < first_regain) & ~any_event
        return seg

    @property
    def session_path(self) -> Path:
        return (self.path / self.meta.get("session", "../session")).resolve()

    @property
    def mesh_path(self) -> Path:
        return self.path / self.meta.get("files", {}).get("mesh", "scene.ply")


def _checked(ob):
    """An obstacle whose parts have a finite 4x4 placement within MAX_COORD_M and finite sizes in
    [0, MAX_COORD_M] (else ValueError): the evaluator samples their volumes on a grid."""
    for part in ob.parts:
        T = part.T_world_part
        dims = part.size if part.kind == "box" else np.array([part.radius, part.length])
        if part.kind not in ("box", "cylinder") or T.shape != (4, 4) or np.shape(dims) != ((3,) if part.kind == "box" else (2,)):
            raise ValueError(f"obstacle {ob.id}: a part of kind {str(part.kind)[:20]!r} with a bad shape")
        if not (np.all(np.isfinite(T)) and np.all(np.isfinite(dims)) and np.all(dims >= 0)
                and np.abs(T[:3, 3]).max() <= MAX_COORD_M and dims.max(initial=0) <= MAX_COORD_M):
            raise ValueError(f"obstacle {ob.id}: part placement or size not finite, negative or beyond {MAX_COORD_M:g} m")
    return ob


def _read_faults(fp: Path) -> list:
    """faults.json's events: each with a type and finite t_start, t_end (the rest is kept as written)."""
    events = read_json(fp, expect=dict).get("events", [])
    if not isinstance(events, list) or not all(isinstance(e, dict) for e in events):
        raise ScanmapError(f"{fp} is not a faults file: 'events' must be a list of objects")
    for k, e in enumerate(events):
        if not isinstance(e.get("type"), str):
            raise ScanmapError(f"{fp}: event {k} has no type")
        for key in ("t_start", "t_end"):
            e[key] = finite_float(e.get(key), f"{fp}: event {k} {key}")
    return events


def load_truth(path: str | Path) -> Truth:
    """Read a truth folder (or its truth.json); raises ScanmapError (one line) if it is not one."""
    from devices.simulator.scene import Obstacle

    path = Path(path)
    if path.name == "truth.json":
        path = path.parent
    mf = path / "truth.json"
    if not mf.exists():
        raise ScanmapError(f"{path} is not a truth folder (no truth.json)")
    meta = read_json(mf, expect=dict)
    if meta.get("format") != TRUTH_FORMAT or meta.get("version") != TRUTH_VERSION:
        raise ScanmapError(f"{mf}: format {str(meta.get('format'))[:40]!r} version {str(meta.get('version'))[:40]!r} "
                           f"is not {TRUTH_FORMAT!r} version {TRUTH_VERSION}")
    settings = meta.get("settings", {})
    if not isinstance(settings, dict) or not isinstance(meta.get("session", ""), str):
        raise ScanmapError(f"{mf}: 'settings' must be an object and 'session' a path")
    finite_float(settings.get("latency_ms", 0.0), f"{mf}: settings.latency_ms")
    files = meta.get("files", {})
    if not isinstance(files, dict) or not all(isinstance(v, str) and v for v in files.values()):
        raise ScanmapError(f"{mf}: 'files' must map names to file names")
    t, T = read_tum(path / files.get("camera_poses", "camera_poses.txt"))
    pts, labs = read_labelled_ply(path / files.get("surface_samples", "surface_samples.ply"))
    op = path / files.get("obstacles", "obstacles.json")
    try:
        obstacles = [_checked(Obstacle.from_dict(o)) for o in read_json(op, expect=dict)["obstacles"]]
    except (KeyError, TypeError, ValueError, AttributeError, OverflowError) as exc:
        raise ScanmapError(f"{path}: cannot read the true obstacles: {type(exc).__name__} {str(exc)[:80]}") from None
    faults = None
    fp = path / files.get("faults", "faults.json")
    if is_file(fp):
        faults = _read_faults(fp)
    return Truth(path, meta, t, T, pts, labs, obstacles, {o.id: o.kind for o in obstacles}, faults)
