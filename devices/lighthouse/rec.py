"""Reader of libsurvive text recordings (`.rec` / `.rec.gz`), tolerant of truncated streams.

One event a line: `<seconds> <device> <op> <fields...>`. Only the events the solver and the
comparisons need are decoded into arrays; the rest are counted. Malformed lines (the cut-off last
line of a truncated stream, garbage) are skipped and counted in `Recording.warnings`.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from scanmap.errors import ScanmapError
from scanmap.safeio import loads_json

from .basestation import pose7_to_T
from .gzio import MAX_LINE, LineCounter, iter_gzip_lines, iter_line_blocks
from .recformat import NUMERIC_OPS as _NUMERIC_OPS, special as _special, table_key
from .recscan import scan_block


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
        """Time span of the recording's tables (`span`)."""
        a, b = self.span
        return float(b - a) if np.isfinite(a) else 0.0

    @property
    def span(self) -> tuple[float, float]:
        """(first, last) time of the recording's tables, (inf, -inf) without any; tables of fewer than 5 rows
        only if there is no other (a damaged line can make a table of its own, under a garbled device name,
        with any time)."""
        tabs = [tab["t"] for d in self.devices.values() for tab in d.events.values() if len(tab["t"])]
        ts = [t for t in tabs if len(t) >= 5] or tabs
        if not ts:
            return np.inf, -np.inf
        return float(min(t.min() for t in ts)), float(max(t.max() for t in ts))


def _to_float(rows: list[list[str]]) -> tuple[np.ndarray, np.ndarray]:
    """(rows as a float array, (len(rows),) bool: the rows kept; a row with a field that is not a number
    is dropped)."""
    import warnings
    ncol = len(rows[0])
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")       # numpy warns (or raises) where a field is not a number
            a = np.fromstring(" ".join(" ".join(r) for r in rows), dtype=np.float64, sep=" ")
    except (ValueError, DeprecationWarning):
        a = np.zeros(0)
    if a.size == len(rows) * ncol:
        return a.reshape(len(rows), ncol), np.ones(len(rows), bool)
    good, keep = [], np.zeros(len(rows), bool)
    for i, r in enumerate(rows):
        try:
            good.append([float(x) for x in r])
            keep[i] = True
        except ValueError:
            pass
    return np.asarray(good, np.float64).reshape(len(good), ncol), keep


def in_sequence(t: np.ndarray, tol_s: float = 1.0) -> np.ndarray:
    """(n,) bool: the rows (in file order) whose time is within `tol_s` of the median of the five around it.

    A recording's line times only grow; a damaged line whose time field took another value (a swapped
    field, a flipped digit: 3e11 s in a 16 s recording) is out of that sequence. A pause of the
    recorder is not: the median sits on the side of the majority of the five.
    """
    if len(t) < 5:
        return np.ones(len(t), bool)
    from numpy.lib.stride_tricks import sliding_window_view
    med = np.sort(sliding_window_view(np.pad(t, 2, mode="reflect"), 5), axis=1)[:, 2]
    return np.abs(t - med) <= tol_s


class RecBuilder:
    """The parts of a recording as its lines are read: numeric rows per (device, op), configs, options,
    base-station poses, counts of lines per (device, op) and of malformed lines.

    Rows come one line at a time (`line`, the reference path) or as converted blocks of a table
    (`add_rows`, the vectorised reader `recscan.scan_block`); each carries its line number, so the
    tables keep the file's order whichever way their rows came.
    """

    def __init__(self) -> None:
        self.blocks: dict[tuple[str, str], list[tuple[np.ndarray, np.ndarray]]] = {}
        self.rows: dict[tuple[str, str], list[tuple[int, list[str]]]] = {}
        self.first: dict[tuple[str, str], int] = {}
        self.configs: dict[str, dict] = {}
        self.lh_poses: dict[str, np.ndarray] = {}
        self.options: dict[str, str] = {}
        self.counts: dict[tuple[str, str], int] = {}
        self.bad = 0
        self.lines = 0
        self.work = None        # the vectorised reader's buffers, kept from block to block

    def count(self, dev: str, op: str, n: int = 1) -> None:
        self.counts[(dev, op)] = self.counts.get((dev, op), 0) + n

    def add_rows(self, key: tuple[str, str], lineno: np.ndarray, a: np.ndarray) -> None:
        """Rows (n, 1 + columns) float, the time first, of lines `lineno` (n,) int."""
        if len(lineno):
            self.blocks.setdefault(key, []).append((lineno, a))
            self._seen(key, int(lineno[0]))

    def _seen(self, key: tuple[str, str], lineno: int) -> None:
        self.first[key] = min(self.first.get(key, lineno), lineno)

    def line(self, line: str, lineno: int) -> None:
        """One line of text (from its first non-blank character)."""
        parts = line.split()
        if len(parts) < 3:
            if parts:
                self.bad += 1
            return
        dev, op = parts[1], parts[2]
        self.count(dev, op)
        try:
            float(parts[0])
        except ValueError:
            self.bad += 1
            return
        if op == "CONFIG":
            try:
                self.configs[dev] = loads_json(line.split("CONFIG", 1)[1], f"{dev} CONFIG", expect=dict)
            except ScanmapError:
                self.bad += 1
            return
        if dev == "OPTION":
            self.options[op] = " ".join(parts[4:])
            return
        cols = _NUMERIC_OPS.get(op)
        if cols is None:
            return
        vals = parts[3:3 + len(cols)]
        # `i`/`I` lines may omit the magnetometer/id tail; L/R pulses are not needed here
        if len(vals) < len(cols):
            if op in ("i", "I") and len(vals) >= 8:
                vals = vals + ["0"] * (len(cols) - len(vals))
            else:
                self.bad += 1
                return
        if _special(dev, op):
            try:
                key = f"LH_POSE {dev}" if op == "LH_POSE" else dev
                self.lh_poses[key] = pose7_to_T([float(x) for x in vals[:7]])
            except (ScanmapError, ValueError):
                self.bad += 1
            return
        key = table_key(dev, op)
        self.rows.setdefault(key, []).append((lineno, [parts[0]] + vals))
        self._seen(key, lineno)

    def _table(self, key: tuple[str, str]) -> np.ndarray:
        """All rows of one table in line order (the line rows converted in one numpy call)."""
        parts = self.blocks.pop(key, [])       # freed as the table is built: a long recording's peak stays low
        rows = self.rows.pop(key, None)
        if rows:
            a, keep = _to_float([r for _, r in rows])
            self.bad += int((~keep).sum())
            parts.append((np.array([n for n, _ in rows])[keep], a))
        if len(parts) == 1:
            return parts[0][1]
        lineno = np.concatenate([p[0] for p in parts])
        a = np.concatenate([p[1] for p in parts])
        return a if rows is None else a[np.argsort(lineno, kind="stable")]

    def finish(self, path: Path | str, warnings: list[str]) -> "Recording":
        devices: dict[str, RecDevice] = {}
        for key in sorted(self.first, key=self.first.get):
            a = self._table(key)
            finite = np.all(np.isfinite(a), axis=1)     # inf/NaN fields would reach int() and indexing downstream
            if not finite.all():
                a = a[finite]
            ok = in_sequence(a[:, 0])                   # a garbled line's time would stretch the recording
            if not ok.all():
                a = a[ok]
            self.bad += int((~finite).sum()) + int((~ok).sum())
            if not len(a):
                continue
            dev, op = key
            d = devices.setdefault(dev, RecDevice(dev))
            cols = ("t",) + _NUMERIC_OPS[op]
            d.events[op] = {c: a[:, i] for i, c in enumerate(cols)}
        for dev, cfg in self.configs.items():
            devices.setdefault(dev, RecDevice(dev)).config = cfg
        warnings = list(warnings)
        if self.bad:
            warnings.append(f"{self.bad} malformed line(s) skipped")
        return Recording(Path(path), devices, self.lh_poses, self.options, warnings, self.lines, self.bad, self.counts)


def parse_rec_text(text: str, path: Path | str = "<memory>", problems: list[str] | None = None) -> Recording:
    """Parse the decompressed text of a recording."""
    return parse_rec_lines(text.splitlines(), path, problems)


def parse_rec_lines(lines: Iterable[str], path: Path | str = "<memory>", problems: list[str] | None = None) -> Recording:
    """Parse the lines of a recording, one at a time (``lines`` may be a generator over a stream).

    The reference reader: `read_rec` gives the same result, reading blocks of lines vectorised."""
    b = RecBuilder()
    for line in lines:
        b.line(line, b.lines)
        b.lines += 1
    return b.finish(path, list(problems or []))


def iter_rec_parts(path: str | Path, part_bytes: int, problems: list[str], counter: LineCounter | None = None
                   ) -> Iterator[Recording]:
    """A recording read as consecutive parts of about `part_bytes` of text each (whole blocks of lines, in file
    order): memory stays at one part's tables however long the recording. Each part is a `Recording` of its
    lines with the configs and options of every line before it too (they come once, at the start) and the
    whole recording's base-station poses (`station_poses`). A recording of fewer bytes is one part, equal to
    `read_rec`'s. Stream damage is appended to
    `problems` (known once the stream is read); `lines` and the malformed-line warning are the part's own.
    """
    p = Path(path)
    if not p.exists():
        raise ScanmapError(f"recording not found: {p}")
    counter = counter if counter is not None else LineCounter()
    b, size, lines, poses = RecBuilder(), 0, 0, None
    try:
        for block in iter_line_blocks(p, problems, counter):
            counter.too_long += scan_block(block, b, MAX_LINE)
            size += len(block)
            if size >= part_bytes:
                if poses is None:
                    poses = station_poses(p)
                yield _part(b, p, counter.lines - lines, poses)
                lines, size, b = counter.lines, 0, _next_builder(b)
    except OSError as e:
        raise ScanmapError(f"cannot read recording {p}: {e.strerror}") from None
    if counter.too_long:
        problems.append(f"{counter.too_long} line(s) over {MAX_LINE} bytes skipped")
    if counter.lines == 0:
        raise ScanmapError(f"no readable lines in recording {p}")
    if counter.lines > lines or not lines:
        yield _part(b, p, counter.lines - lines, poses)


def station_poses(path: Path) -> dict[str, np.ndarray]:
    """The base-station poses of a whole recording (`Recording.lh_poses`: the last line of each wins) from one
    pass over its text that parses only their lines: libsurvive writes them again as its calibration
    improves, and a recording read in parts uses the final ones throughout, as one read as a whole does."""
    b = RecBuilder()
    for block in iter_line_blocks(path, []):
        starts = set()
        for key in (b"LH_POSE", b"previous_LH"):
            i = block.find(key)
            while i >= 0:
                starts.add(block.rfind(b"\n", 0, i) + 1)
                i = block.find(key, i + 1)
        for a in sorted(starts):
            end = block.find(b"\n", a)
            b.line(block[a:end if end >= 0 else len(block)].decode("utf-8", errors="replace").lstrip(), 0)
    return b.lh_poses


def _part(b: RecBuilder, path: Path, lines: int, poses: dict | None) -> Recording:
    rec = b.finish(path, [])
    rec.lines = lines
    if poses is not None:
        rec.lh_poses = dict(poses)
    return rec


def _next_builder(b: RecBuilder) -> RecBuilder:
    """A builder for the next part: the lines that come once (configs, options, station poses) carried on."""
    nb = RecBuilder()
    nb.configs, nb.lh_poses, nb.options = b.configs, b.lh_poses, b.options
    return nb


def read_rec(path: str | Path, vectorised: bool = True) -> Recording:
    """Read a libsurvive recording; a truncated gzip stream keeps every complete line before the cut.

    Read incrementally, block by block of lines (`gzio.iter_line_blocks`): a gzip bomb of newlines
    or a recording of hours never becomes one text in memory, and a line cut by a truncated stream
    is dropped rather than parsed as half a number. Each block is split and converted vectorised
    (`recscan.scan_block`); ``vectorised=False`` parses line by line (the reference, same result).
    """
    p = Path(path)
    if not p.exists():
        raise ScanmapError(f"recording not found: {p}")
    problems: list[str] = []
    counter = LineCounter()
    try:
        if vectorised:
            b = RecBuilder()
            for block in iter_line_blocks(p, problems, counter):
                counter.too_long += scan_block(block, b, MAX_LINE)
            rec = b.finish(p, [])
        else:
            rec = parse_rec_lines(iter_gzip_lines(p, problems, counter), p)
    except OSError as e:
        raise ScanmapError(f"cannot read recording {p}: {e.strerror}") from None
    rec.warnings = list(problems) + rec.warnings      # stream damage is known only once it is read
    if counter.too_long:
        rec.warnings.append(f"{counter.too_long} line(s) over {MAX_LINE} bytes skipped")
    rec.lines = counter.lines
    if rec.lines == 0:
        raise ScanmapError(f"no readable lines in recording {p}")
    return rec
