"""Reader of libsurvive text recordings (`.rec` / `.rec.gz`), tolerant of truncated streams.

One event a line: `<seconds> <device> <op> <fields...>`. Only the events the solver and the
comparisons need are decoded into arrays; the rest are counted. Malformed lines (the cut-off last
line of a truncated stream, garbage) are skipped and counted in `Recording.warnings`.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

import numpy as np

from scanmap.errors import ScanmapError
from scanmap.safeio import loads_json

from .basestation import pose7_to_T
from .gzio import MAX_LINE, LineCounter, iter_gzip_lines

# op -> (column names, number of numeric fields expected after the op)
_NUMERIC_OPS = {
    "i": ("mask", "timecode", "ax", "ay", "az", "gx", "gy", "gz", "mx", "my", "mz", "id"),
    "I": ("mask", "timecode", "ax", "ay", "az", "gx", "gy", "gz", "mx", "my", "mz", "id"),
    "B": ("channel", "sensor", "timecode", "plane", "angle"),
    "W": ("channel", "sensor", "timecode", "half_clock"),
    "Y": ("channel", "timecode", "ootx", "gen"),
    "A": ("sensor", "acode", "timecode", "length", "angle", "lh"),
    "C": ("sensor", "timecode", "length"),
    "POSE": ("x", "y", "z", "qw", "qx", "qy", "qz"),
    "EXTERNAL_POSE": ("x", "y", "z", "qw", "qx", "qy", "qz"),
    "LH_POSE": ("x", "y", "z", "qw", "qx", "qy", "qz"),
    "IMU_SCALES": ("gyro_scale_mode", "acc_scale_mode"),
}


@dataclass
class RecDevice:
    name: str
    config: dict | None = None
    # op -> dict of column -> (n,) float64 array, plus "t" (the recording's seconds)
    events: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)

    def table(self, op: str) -> dict[str, np.ndarray]:
        """Columns of one event type; empty arrays if the device never produced it."""
        if op in self.events:
            return self.events[op]
        cols = ("t",) + _NUMERIC_OPS.get(op, ())
        return {c: np.zeros(0) for c in cols}

    def count(self, op: str) -> int:
        return len(self.table(op)["t"])

    def poses(self, op: str = "POSE") -> tuple[np.ndarray, np.ndarray]:
        """(t (n,), T_world_device (n,4,4)) from POSE or EXTERNAL_POSE lines."""
        tab = self.table(op)
        if len(tab["t"]) == 0:
            return np.zeros(0), np.zeros((0, 4, 4))
        v = np.stack([tab[c] for c in _NUMERIC_OPS["POSE"]], axis=1)
        q = v[:, 3:7] / np.linalg.norm(v[:, 3:7], axis=1, keepdims=True)
        from scanmap.geometry import T_from_pose7
        return tab["t"].copy(), T_from_pose7(v[:, :3], q[:, [1, 2, 3, 0]])


@dataclass
class Recording:
    path: Path
    devices: dict[str, RecDevice]
    lh_poses: dict[str, np.ndarray]     # "LH_POSE <index>" -> T; "previous_LH<channel>" -> T
    options: dict[str, str]
    warnings: list[str]
    lines: int
    bad_lines: int
    op_counts: dict[tuple[str, str], int]

    @property
    def duration(self) -> float:
        ts = [tab["t"] for d in self.devices.values() for tab in d.events.values() if len(tab["t"])]
        if not ts:
            return 0.0
        return float(max(t.max() for t in ts) - min(t.min() for t in ts))


def _to_float(rows: list[list[str]]) -> tuple[np.ndarray, int]:
    """(rows as a float array, number of rows dropped for a field that is not a number)."""
    import warnings
    ncol = len(rows[0])
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")       # numpy warns (or raises) where a field is not a number
            a = np.fromstring(" ".join(" ".join(r) for r in rows), dtype=np.float64, sep=" ")
    except (ValueError, DeprecationWarning):
        a = np.zeros(0)
    if a.size == len(rows) * ncol:
        return a.reshape(len(rows), ncol), 0
    else:
        good = []
        for r in rows:
            try:
                good.append([float(x) for x in r])
            except ValueError:
                pass
        return np.asarray(good, np.float64).reshape(len(good), len(rows[0])), len(rows) - len(good)


def parse_rec_text(text: str, path: Path | str = "<memory>", problems: list[str] | None = None) -> Recording:
    """Parse the decompressed text of a recording."""
    return parse_rec_lines(text.splitlines(), path, problems)


def parse_rec_lines(lines: Iterable[str], path: Path | str = "<memory>", problems: list[str] | None = None) -> Recording:
    """Parse the lines of a recording, one at a time (``lines`` may be a generator over a stream)."""
    rows: dict[tuple[str, str], list[list[float]]] = {}
    configs: dict[str, dict] = {}
    lh_poses: dict[str, np.ndarray] = {}
    options: dict[str, str] = {}
    counts: dict[tuple[str, str], int] = {}
    warnings = list(problems or [])
    n_lines = bad = 0
    for line in lines:
        n_lines += 1
        parts = line.split()
        if len(parts) < 3:
            if parts:
                bad += 1
            continue
        dev, op = parts[1], parts[2]
        counts[(dev, op)] = counts.get((dev, op), 0) + 1
        try:
            t = float(parts[0])
        except ValueError:
            bad += 1
            continue
        if op == "CONFIG":
            try:
                configs[dev] = loads_json(line.split("CONFIG", 1)[1], f"{dev} CONFIG", expect=dict)
            except ScanmapError:
                bad += 1
            continue
        if dev == "OPTION":
            options[op] = " ".join(parts[4:])
            continue
        cols = _NUMERIC_OPS.get(op)
        if cols is None:
            continue
        vals = parts[3:3 + len(cols)]
        # `i`/`I` lines may omit the magnetometer/id tail; L/R pulses are not needed here
        if len(vals) < len(cols):
            if op in ("i", "I") and len(vals) >= 8:
                vals = vals + ["0"] * (len(cols) - len(vals))
            else:
                bad += 1
                continue
        if op == "LH_POSE" or (op == "EXTERNAL_POSE" and dev.startswith("previous_LH")):
            try:
                key = f"LH_POSE {dev}" if op == "LH_POSE" else dev
                lh_poses[key] = pose7_to_T([float(x) for x in vals[:7]])
            except (ScanmapError, ValueError):
                bad += 1
            continue
        if op == "EXTERNAL_POSE" and dev.startswith("replay_"):
            dev = dev[len("replay_"):]
        # the numbers are converted per table at the end, in one numpy call (per-value float() was
        # most of the reading time)
        rows.setdefault((dev, op), []).append([parts[0]] + vals)

    devices: dict[str, RecDevice] = {}
    for (dev, op), r in rows.items():
        a, n_bad = _to_float(r)
        finite = np.all(np.isfinite(a), axis=1)     # inf/NaN fields would reach int() and indexing downstream
        a = a[finite]
        bad += n_bad + int((~finite).sum())
        if not len(a):
            continue
        d = devices.setdefault(dev, RecDevice(dev))
        cols = ("t",) + _NUMERIC_OPS[op]
        d.events[op] = {c: a[:, i] for i, c in enumerate(cols)}
    for dev, cfg in configs.items():
        devices.setdefault(dev, RecDevice(dev)).config = cfg
    if bad:
        warnings.append(f"{bad} malformed line(s) skipped")
    return Recording(Path(path), devices, lh_poses, options, warnings, n_lines, bad, counts)


def read_rec(path: str | Path) -> Recording:
    """Read a libsurvive recording; a truncated gzip stream keeps every complete line before the cut."""
    p = Path(path)
    if not p.exists():
        raise ScanmapError(f"recording not found: {p}")
    problems: list[str] = []
    counter = LineCounter()
    try:
        # line by line from the stream: a 400 KB gzip bomb of newlines must not become 400 MB of text;
        # a line cut by a truncated stream is dropped rather than parsed as half a number
        rec = parse_rec_lines(iter_gzip_lines(p, problems, counter), p, problems)
    except OSError as e:
        raise ScanmapError(f"cannot read recording {p}: {e.strerror}") from None
    rec.warnings = list(problems) + rec.warnings      # stream damage is known only once it is read
    if counter.too_long:
        rec.warnings.append(f"{counter.too_long} line(s) over {MAX_LINE} bytes skipped")
    rec.lines = counter.lines
    if rec.lines == 0:
        raise ScanmapError(f"no readable lines in recording {p}")
    return rec
