"""Solve a whole libsurvive recording (`.rec.gz`) or usbmon capture (`.pcap.gz`): poses per device.

The one path `scanmap lighthouse solve`/`info` and the benchmarks share: read the file, find the base
stations (calibration file, the recording's own station poses, or, for a capture without a
calibration file, the stations seen with the first one as the world frame), solve every device
with angles, and keep what the figure of merit and the comparisons need (the device's data span,
the stations it saw, its IMU stream and the reference poses the file carries).
"""
from __future__ import annotations

import itertools
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from scanmap.errors import ScanmapError

from .accel import AccelFused, fuse_positions
from .basestation import BaseStation, load_basestations
from .model import TrackedObject, object_from_config
from .smooth import Smoothed, smooth_poses
from .solver import (WARM_CHUNK, CycleSolver, PoseSolution, SolverConfig, concat_solutions, consume_concat,
                     short_recording_cfg, solve_devices, solve_measurements)


@dataclass
class DeviceSolve:
    name: str
    serial: str
    obj: TrackedObject
    sol: PoseSolution
    t_span: tuple[float, float]                  # first / last sample of the device (light or IMU), s
    stations_seen: list[int]                     # indices into the stations with angles of this device
    # the reference poses the file carries, as (kind, t (n,), position + quaternion xyzw (n,7)): 64 bytes a pose
    # where 4x4 matrices take 136 (a long recording's largest result); `reference` gives them as matrices
    ref7: tuple[str, np.ndarray, np.ndarray] | None = None
    imu: tuple[np.ndarray, np.ndarray] | None = None              # (t (n,) s, gyro (n,3) rad/s, pose frame)
    imu_saturated: np.ndarray | None = None                       # (n,) bool: gyro at full scale
    smoothed: Smoothed | None = None    # the gyro fusion applied to sol's poses (None: light only)
    accel: AccelFused | None = None     # the accelerometer fusion of their positions after it (None: not run)
    acc: tuple | None = None            # (specific force (n,3) m/s^2 IMU frame, T_pose_imu, saturated (n,)), as imu

    @property
    def reference(self) -> tuple[str, np.ndarray, np.ndarray] | None:
        """(kind, t (n,), T_world_obj (n,4,4)) of the reference poses, or None."""
        if self.ref7 is None:
            return None
        from scanmap.geometry import T_from_pose7
        kind, t, p7 = self.ref7
        return kind, t, T_from_pose7(p7[:, :3], p7[:, 3:])

    @property
    def duration_s(self) -> float:
        return float(self.t_span[1] - self.t_span[0])

    def imu_poses(self):
        """(t (n,), T_world_obj (n,4,4), valid (n,)) at the IMU rate: the gyro between the fixes, and the positions
        through the accelerometer where its fusion ran (accel.accel_rate_poses), else imu.imu_rate_poses'."""
        from .accel import accel_rate_poses
        from .imu import imu_rate_poses
        if self.accel is not None and self.accel.used.any() and self.acc is not None:
            bad = self.acc[2] if self.imu_saturated is None else self.acc[2] | self.imu_saturated
            return accel_rate_poses(self.sol, *self.imu, self.acc[0], self.acc[1], self.accel, bad=bad)
        return imu_rate_poses(self.sol, *self.imu)


@dataclass
class SourceSolve:
    path: Path
    kind: str                                    # "rec" | "pcap"
    duration_s: float
    stations: list[BaseStation]
    station_source: str
    devices: list[DeviceSolve] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    read_s: float = 0.0
    solve_s: float = 0.0


def default_cycle(stations: list[BaseStation]) -> float:
    """One rotor turn: 20 ms for LH2 (50-54 Hz), a 30 Hz sweep pair for LH1."""
    return 0.02 if all(b.gen == 2 for b in stations) else 1 / 30


def stations_from_capture(stream) -> tuple[list[BaseStation], str]:
    """Base stations of a capture without a calibration file: the LH2 channels seen in its syncs.

    Calibration from the OOTX frames decoded in the capture (else none: the ideal sweep model);
    the station seen most becomes the world frame (identity pose), the others have no pose and
    are left out. Returns (stations, description).
    """
    sync = np.asarray(stream.lh2_sync, float).reshape(-1, 5)
    sweep = np.asarray(stream.lh2_sweep, float).reshape(-1, 5)
    chans = sorted(int(c) for c in np.unique(sync[:, 1])) if len(sync) else []
    if not chans:
        raise ScanmapError(f"{stream.name}: no LH2 sync seen, and no base-station calibration file to go by")
    counts = {c: int(np.sum(sweep[:, 1] == c)) for c in chans}
    first = max(chans, key=lambda c: counts[c])
    frames = stream.ootx_frames()
    out = []
    for i, c in enumerate(chans):
        f = frames.get(c)
        out.append(BaseStation(i, c, int(f.fields.get("id", 0)) if f else 0, np.eye(4) if c == first else None,
                               f.cal if f else np.zeros((2, 7)), 2))
    cal = "OOTX calibration" if frames else "no calibration received (ideal sweep model)"
    desc = f"no calibration file: world = frame of base station ch{first}; {cal}"
    if len(chans) > 1:
        desc += "; stations " + ", ".join(f"ch{c}" for c in chans if c != first) + " have no pose and are not used"
    return out, desc


def _reference(d, clocks: dict | None = None) -> tuple[str, np.ndarray, np.ndarray] | None:
    """(kind, t (n,), T (n,4,4)) of the reference poses a recording's device carries, on the device's clock
    (replay.reference_device_times: the clock of the solved poses), in time order; None if there are none."""
    from .replay import reference_device_times
    for kind in ("EXTERNAL_POSE", "POSE"):
        t, T = d.poses(kind)
        if len(t) >= 2:
            t = reference_device_times(d, t, clocks)
            o = np.argsort(t, kind="stable")
            return kind, t[o], T[o]
    return None


def _rec_imu(d, frame: str, clocks: dict | None = None):
    """(t (n,), gyro (n,3) rad/s in the pose frame, saturated (n,) bool) of a recording's device, or None."""
    from .imu import gyro_in_pose_frame, gyro_saturated, host_time
    imu = d.table("i")
    if len(imu["t"]) < 2 or d.config is None:
        return None
    t = host_time(clocks, "i", imu["timecode"], imu["t"])
    raw = np.stack([imu["gx"], imu["gy"], imu["gz"]], 1)
    modes = d.table("IMU_SCALES")["gyro_scale_mode"]
    mode = modes[-1] if len(modes) else None
    return t, gyro_in_pose_frame(d.config, raw, frame, mode), gyro_saturated(raw)


def _rec_acc(d, frame: str):
    """(specific force (n,3) m/s^2 in the IMU frame, T_pose_imu (4,4), saturated (n,) bool) of a recording's
    device, sample for sample with `_rec_imu`; or None."""
    from .imu import acc_in_imu_frame, gyro_saturated
    imu = d.table("i")
    if len(imu["t"]) < 2 or d.config is None:
        return None
    raw = np.stack([imu["ax"], imu["ay"], imu["az"]], 1)
    modes = d.table("IMU_SCALES")["acc_scale_mode"]
    return (acc_in_imu_frame(d.config, raw, modes[-1] if len(modes) else None), _pose_imu(d.config, frame),
            gyro_saturated(raw))


def _pose_imu(cfg: dict, frame: str) -> np.ndarray:
    from scanmap.geometry import invert
    from .model import pose_frame
    return invert(pose_frame(cfg, frame)) @ pose_frame(cfg, "imu")


def _stream_imu(st, frame: str, a: np.ndarray | None = None, clocks: dict | None = None):
    """As `_rec_imu`, for a decoded USB stream, or of its IMU rows `a` (n,8) (st.imu_array()) taken out of it part
    by part, their device clock carried across the parts in `clocks`."""
    from .imu import gyro_in_pose_frame, gyro_saturated, host_time
    a = st.imu_array() if a is None else a
    if len(a) < 2 or st.config is None:
        return None
    mode = st.imu_scale_modes[0] if st.imu_scale_modes else None
    return (host_time(clocks, "imu", a[:, 1], a[:, 0]), gyro_in_pose_frame(st.config, a[:, 5:8], frame, mode),
            gyro_saturated(a[:, 5:8]))


def _stream_acc(st, frame: str, a: np.ndarray | None = None):
    """As `_rec_acc`, for a decoded USB stream (the acc range mode of feature report 0x01 if seen)."""
    from .imu import acc_in_imu_frame, gyro_saturated
    a = st.imu_array() if a is None else a
    if len(a) < 2 or st.config is None:
        return None
    mode = st.imu_scale_modes[1] if st.imu_scale_modes else None
    return acc_in_imu_frame(st.config, a[:, 2:5], mode), _pose_imu(st.config, frame), gyro_saturated(a[:, 2:5])


def _add_device(res: SourceSolve, ds: DeviceSolve, imu, smooth: bool, acc=None) -> None:
    """Append `ds` fused with its IMU (`_fuse_device`)."""
    _fuse_device(res, ds, imu, smooth, acc)
    res.devices.append(ds)


def _fuse_device(res: SourceSolve, ds: DeviceSolve, imu, smooth: bool, acc=None, label: str = "") -> None:
    """`ds` with its IMU stream `imu` ((t, gyro, saturated) or None); with `smooth`, its poses
    fused with the gyro (smooth.smooth_poses; its CPU time counts as solving), and the gyro corrected
    by the range factor and residual bias the fusion found (so IMU-rate poses use them too); then,
    with the accelerometer `acc` ((specific force, T_pose_imu, saturated) sample for sample, or None),
    their positions (accel.fuse_positions). A refusal is warned as `label` (default the device's name)."""
    label = label or ds.name
    if imu is not None:
        ds.imu, ds.imu_saturated = (imu[0], imu[1]), imu[2]
    if smooth and imu is not None and ds.sol.valid.any():
        w0, c0 = time.perf_counter(), time.thread_time()
        ds.smoothed = smooth_poses(ds.sol, imu[0], imu[1], saturated=imu[2])
        ds.sol.T_world_obj = ds.smoothed.T_world_obj
        if ds.smoothed.used.any():
            ds.imu = (imu[0], ds.smoothed.corrected_gyro(imu[0], imu[1]))
        if ds.smoothed.refused:
            res.warnings.append(f"{label}: {ds.smoothed.refused}")
        elif acc is not None and len(acc[0]) == len(imu[0]):
            ds.acc = acc
            ds.accel = fuse_positions(ds.sol, ds.imu[0], ds.imu[1], acc[0], acc[1], bad=imu[2] | acc[2])
            ds.sol.T_world_obj = ds.accel.T_world_obj
            if ds.accel.refused:
                res.warnings.append(f"{label}: {ds.accel.refused}")
        ds.sol.solve_s += time.perf_counter() - w0
        ds.sol.solve_cpu_s += time.thread_time() - c0


def _span(*ts) -> tuple[float, float]:
    ts = [np.asarray(t, float) for t in ts if t is not None and len(t)]
    if not ts:
        return (0.0, 0.0)
    return float(min(t.min() for t in ts)), float(max(t.max() for t in ts))


def _has_angles(name: str, meas, stations: list[BaseStation], channels_seen: list[int], res: "SourceSolve") -> bool:
    """False (and a warning) when none of the device's angles belongs to a station with a pose."""
    if len(meas[0]):
        return True
    have = ", ".join(f"ch{b.channel}" for b in stations if b.T_world_lh is not None) or "none"
    seen = ", ".join(f"ch{c}" for c in channels_seen) or "none"
    res.warnings.append(f"{name}: no angles from the calibrated base stations (calibration has {have}, the "
                        f"device saw {seen}): wrong calibration file?")
    return False


def _wanted(name: str, serial: str, devices) -> bool:
    return not devices or name in devices or serial in devices


PART_BYTES = 32 << 20       # a long recording is read in parts of this much text (~50 s of a 3-device LH2 one)
PART_S = 30.0               # a capture streamed out (`solve_file`'s sink) is decoded in parts of this much time
KEEP_SYNCS = 256            # ... its devices' last syncs kept from part to part (the next sweeps' anchors)


@dataclass
class _RecRun:
    """One device of a recording read in parts (`_solve_rec`): its solver and clocks carried from part to part,
    the measurements not solved yet, and what the fusion and the figure of merit need, part by part."""
    name: str
    serial: str
    obj: TrackedObject
    clocks: dict = field(default_factory=dict)
    solver: CycleSolver | None = None
    origin: float | None = None                  # cycles counted from the first measurement
    pending: list = field(default_factory=list)  # measurement tuples not solved yet
    sols: list = field(default_factory=list)
    imu: list = field(default_factory=list)
    acc: list = field(default_factory=list)
    ref: list = field(default_factory=list)
    lh_seen: set = field(default_factory=set)
    channels: set = field(default_factory=set)
    n_raw: int = 0                               # measurements read (before the solver's filter)
    t_first: float = np.inf
    t_last: float = -np.inf
    seg_start: float | None = None               # streamed (`_stream_run`): where the next segment's core starts
    segments: int = 0                            # ... and how many were handed on
    stations: list | None = None                 # a capture's device: its own stations (else the recording's)

    def add(self, rec, d, stations: list[BaseStation], frame: str) -> None:
        from .replay import measurements_from_recording
        meas = measurements_from_recording(rec, self.name, stations, self.clocks)
        self.channels.update(int(c) for c in np.unique(d.table("B")["channel"]))
        imu = _rec_imu(d, frame, self.clocks)
        self._add(meas, imu, None if imu is None else _rec_acc(d, frame), _reference(d, self.clocks),
                  d.table("i")["t"] if d.count("i") else None)

    def add_stream(self, st, frame: str) -> None:
        """The sweeps and IMU samples a decoded USB stream `st` got since the last call, taken out of it (the
        syncs of the last `KEEP_SYNCS` stay to anchor the next sweeps; its other lists are emptied)."""
        from .replay import measurements_from_stream
        meas = measurements_from_stream(st, self.stations, self.obj, self.clocks)
        self.channels.update(int(c) for c in np.asarray(st.lh2_sweep, float).reshape(-1, 5)[:, 1])
        a = st.imu_array()
        st.lh2_sweep, st.lh2_sync, st.imu, st.light_lh1, st.rf_packets = [], st.lh2_sync[-KEEP_SYNCS:], [], [], []
        imu = _stream_imu(st, frame, a, self.clocks)
        self._add(meas, imu, None if imu is None else _stream_acc(st, frame, a), None,
                  None if imu is None else imu[0])

    def _add(self, meas, imu, acc, ref, t_imu) -> None:
        self.pending.append(meas)
        self.n_raw += len(meas[0])
        self.lh_seen.update(int(k) for k in np.unique(meas[1]))
        if imu is not None:
            self.imu.append(imu)
            self.acc.append(acc)
        if ref is not None:
            from scipy.spatial.transform import Rotation
            kind, t, T = ref
            self.ref.append((kind, t, np.hstack([T[:, :3, 3], Rotation.from_matrix(T[:, :3, :3]).as_quat()])))
        if len(meas[0]) or t_imu is not None:
            a, b = _span(meas[0], t_imu)
            self.t_first, self.t_last = min(self.t_first, a), max(self.t_last, b)

    def take(self, stations: list[BaseStation], cfg: SolverConfig, final: bool):
        """The pending measurements up to the last cycle begun (all of them when `final`), filtered and sorted;
        the rest stay pending. None if there are none (when `final`: an empty set for a device whose angles
        were all filtered out, solved as before to an empty solution)."""
        if not self.n_raw or not self.pending:
            return None
        m = tuple(np.concatenate([p[i] for p in self.pending]) for i in range(5))
        if self.solver is None:
            self.solver = CycleSolver(self.obj, stations, short_recording_cfg(cfg, m[0]))
        m = self.solver.filter(*m)
        cut = len(m[0])
        if not final and cut:
            if self.origin is None:
                self.origin = float(m[0][0])
            # whole chunks of warm-started cycles only, the last one begun left out: the cycles are grouped
            # as in one solve of the whole recording, so the poses are the same
            k = np.floor((m[0] - self.origin) / self.solver.cfg.cycle_s)
            first = np.flatnonzero(np.r_[True, k[1:] != k[:-1]])
            n = len(first) - 1
            n -= n % WARM_CHUNK
            cut = int(first[n])
        self.pending = [tuple(a[cut:] for a in m)] if cut < len(m[0]) else []
        if final:
            return m if cut or not self.sols else None
        return tuple(a[:cut] for a in m) if cut else None


class _Packed:
    """The rows a device without LH2 sweeps yet (bare light pulses, or no light so far) decoded, taken out of its
    stream part by part as float64 arrays: (n,4) light pulses and (n,8) IMU samples, 32 and 64 B a row instead of
    about 170 and 300 as lists of tuples. Solved whole at the end (`_solve_capture_device`), so memory still grows
    with the capture, 5x slower."""

    def __init__(self) -> None:
        self.light: list[np.ndarray] = []
        self.imu: list[np.ndarray] = []

    def take(self, d) -> None:
        rows = d.take_rows(KEEP_SYNCS)
        if rows["light_lh1"]:
            self.light.append(np.asarray(rows["light_lh1"], float).reshape(-1, 4))
        if rows["imu"]:
            self.imu.append(np.asarray(rows["imu"], float).reshape(-1, 8))

    def give_back(self, d, whole: bool) -> None:
        """The packed rows put back in front of `d`'s: the IMU samples to a run that begins (its light pulses are
        not used); with `whole`, both as arrays, for the whole solve."""
        if whole:
            d.light_lh1 = np.concatenate(self.light + [np.asarray(d.light_lh1, float).reshape(-1, 4)])
            d.imu = np.concatenate(self.imu + [d.imu_array()])
        elif self.imu:
            d.imu[:0] = list(np.concatenate(self.imu))
        self.light, self.imu = [], []


def _solve_rec(path: Path, calib: list[BaseStation], devices, frame, cfg_for, progress, res: SourceSolve,
               smooth: bool = True, part_bytes: int = PART_BYTES, sink=None, segment: tuple | None = None):
    """Read and solve a recording part by part (`rec.iter_rec_parts`): memory holds one part's tables and
    the devices' results, however long the recording; a recording of one part is solved as a whole. With
    `sink`, the results are handed on segment by segment (`_stream_run`) and not held."""
    from .gzio import LineCounter
    from .rec import iter_rec_parts
    from .replay import stations_for_recording
    problems, counter, runs, bad, span = [], LineCounter(), {}, 0, [np.inf, -np.inf]
    parts = iter_rec_parts(path, part_bytes, problems, counter)
    stations, w0 = None, time.perf_counter()
    for k in itertools.count():
        t0 = time.perf_counter()
        rec = next(parts, None)
        res.read_s += time.perf_counter() - t0
        if rec is None:
            break
        if stations is None:        # (every part has the whole recording's station poses)
            stations, res.station_source = stations_for_recording(rec, calib)
            res.stations = stations
        bad += rec.bad_lines
        a, b = rec.span
        span = [min(span[0], a), max(span[1], b)]
        _read_part(rec, stations, runs, devices, frame)
        rec = None
        if k:
            _solve_pending(runs, stations, cfg_for, progress, False, counter, path, w0)
            for run in runs.values() if sink else ():
                _stream_run(run, res, smooth, sink, False, segment)
    res.warnings[:0] = problems + ([f"{bad} malformed line(s) skipped"] if bad else [])
    res.duration_s = float(span[1] - span[0]) if np.isfinite(span[0]) else 0.0
    if stations is None:
        return
    _solve_pending(runs, stations, cfg_for, progress, True, counter, path, w0)
    for name, run in sorted(runs.items()):
        if not run.sols and not run.segments:
            _has_angles(name, (np.zeros(0),), stations, sorted(run.channels), res)
            continue
        if sink:
            _stream_run(run, res, smooth, sink, True, segment)
            continue
        ds, imu, acc = _run_solve(run), _cat_imu(run.imu), _cat_imu(run.acc, acc=True)
        run.sols, run.imu, run.acc, run.ref = [], [], [], []     # (the parts: freed before the fusion)
        _add_device(res, ds, imu, smooth, acc)


def _read_part(rec, stations: list[BaseStation], runs: dict, devices, frame: str) -> None:
    for name, d in sorted(rec.devices.items()):
        if d.config is None or not (d.count("B") or d.count("A") or d.count("C")):
            continue
        run = runs.get(name)
        if run is None:
            serial = str(d.config.get("device_serial_number", "") or "")
            if not _wanted(name, serial, devices):
                continue
            run = runs[name] = _RecRun(name, serial, object_from_config(name, d.config, frame))
        run.add(rec, d, stations, frame)


def _solve_pending(runs: dict, stations, cfg_for, progress, final: bool, counter, path: Path, w0: float) -> None:
    """Solve what the devices have pending (but each one's last cycle begun, unless `final`); the devices'
    cycles side by side as their warm starts share the LM batches."""
    jobs = [(run, m) for run in runs.values()
            if (m := run.take(run.stations or stations, cfg_for(run.stations or stations), final)) is not None]
    if not jobs:
        return
    prog = None
    if progress:
        size = max(path.stat().st_size, 1)
        share = 1.0 if final or counter.file is None or counter.file.closed else max(counter.file.tell() / size, 1e-3)

        def prog(k, a, b, w):
            run, m = jobs[k]
            done = float(m[0][0]) - run.t_first + a
            # (the time since the recording's first part: reading counts, as it does for a whole read)
            progress(run.name, done, max(done, (run.t_last - run.t_first) / share), time.perf_counter() - w0)
    sols = solve_devices([(run.solver, m) for run, m in jobs], prog, origins=[run.origin for run, _ in jobs])
    for (run, _), sol in zip(jobs, sols):
        run.sols.append(sol)


def _columns(parts: list, k: int) -> list:
    """Column `k` of each part's tuple, the tuples' hold on it dropped (for solver.consume_concat)."""
    col = []
    for i, p in enumerate(parts):
        col.append(p[k])
        parts[i] = p[:k] + (None,) + p[k + 1:]
    return col


def _run_solve(run: _RecRun) -> DeviceSolve:
    span = (run.t_first, run.t_last) if np.isfinite(run.t_first) else (0.0, 0.0)
    sols, run.sols = run.sols, []
    return DeviceSolve(run.name, run.serial, run.obj, concat_solutions(sols, consume=True), span, sorted(run.lh_seen),
                       _cat_ref(run.ref))


def _cat_ref(parts: list):
    """The parts' reference poses (kind, t, pose7) as one, in time order, consuming the list; None without any."""
    if not parts:
        return None
    kind = parts[0][0]
    t = consume_concat(_columns(parts, 1))
    T = consume_concat(_columns(parts, 2))
    if not np.all(t[1:] >= t[:-1]):
        o = np.argsort(t, kind="stable")
        t, T = t[o], T[o]
    return kind, t, T


def segment_s() -> tuple[float, float]:
    """(core, margin) s of a segment of a streamed recording (`solve_file`'s `sink`): a core with a margin on
    either side is one window of the gyro fusion (smooth._windows), which has the same margins."""
    from .smooth import SmoothConfig
    sc = SmoothConfig()
    return sc.window_s - sc.margin_s, sc.margin_s


IMU_PAD_S = 0.5     # a segment's IMU stream reaches this far past its first and last cycle


def _stream_run(run: _RecRun, res: SourceSolve, smooth: bool, sink, final: bool, segment: tuple | None = None) -> None:
    """Hand `sink(DeviceSolve, core)` the device's poses segment by segment, each as soon as its core and the
    margin after it are solved (all that is left when `final`), fused with the IMU (`_fuse_device`) over the
    core and `margin` s of cycles either side; keep only the margin the next segment needs. Memory holds a
    segment and a part, however long the recording. `core` (t0, t1): the segment's cycles that are its own
    (t0 <= t < t1; the first segment's from -inf, the last one's to inf): the margins are its neighbours'.
    `segment`: (core, margin) s, default `segment_s()`."""
    if not run.sols:
        return
    core, margin = segment or segment_s()
    sol = concat_solutions(run.sols, consume=True)
    imu, acc, ref = _cat_imu(run.imu), _cat_imu(run.acc, acc=True), _cat_ref(run.ref)
    run.sols = run.imu = run.acc = run.ref = None
    if run.seg_start is None:
        run.seg_start = float(sol.t[0]) if len(sol.t) else run.t_first
    while True:
        end = run.seg_start + core
        last = final and not (len(sol.t) and sol.t[-1] >= end + margin)
        if not last and not (len(sol.t) and sol.t[-1] >= end + margin):
            break
        lo, hi = run.seg_start - margin, np.inf if last else end + margin
        a, b = -np.inf if not run.segments else run.seg_start, np.inf if last else end
        seg = sol.select((sol.t >= lo) & (sol.t < hi))
        sol.solve_s = sol.solve_cpu_s = 0.0          # (counted once: in the segment that had them)
        m = None if imu is None else (imu[0] >= lo - IMU_PAD_S) & (imu[0] < hi + IMU_PAD_S)
        ds = DeviceSolve(run.name, run.serial, run.obj, seg, (max(run.t_first, a), min(run.t_last, b)),
                         sorted(run.lh_seen), _slice_ref(ref, lo, hi))
        _fuse_device(res, ds, _mask_cols(imu, m, (0, 1, 2)), smooth, _mask_cols(acc, m, (0, 2)),
                     f"{run.name} {max(run.t_first, a):.1f}-{min(run.t_last, b):.1f} s")
        res.solve_s += ds.sol.solve_s
        sink(ds, (a, b))
        run.segments += 1
        if last:
            break
        run.seg_start = end
    lo = run.seg_start - margin
    m = None if imu is None else imu[0] >= lo - IMU_PAD_S
    run.sols = [] if final else [sol.select(sol.t >= lo)]
    run.imu = [] if final or imu is None else [_mask_cols(imu, m, (0, 1, 2))]
    run.acc = [] if final or acc is None else [_mask_cols(acc, m, (0, 2))]
    run.ref = [] if final or ref is None else [_slice_ref(ref, lo, np.inf)]


def _mask_cols(cols: tuple | None, m: np.ndarray | None, which: tuple[int, ...]) -> tuple | None:
    """`cols` with the columns `which` taken where `m` (n,) bool (the others, e.g. a T_pose_imu, as they are)."""
    if cols is None or m is None:
        return cols
    return tuple(c[m] if i in which else c for i, c in enumerate(cols))


def _slice_ref(ref, lo: float, hi: float):
    if ref is None:
        return None
    kind, t, p7 = ref
    m = (t >= lo) & (t < hi)
    return (kind, t[m], p7[m]) if m.sum() >= 2 else None


def _cat_imu(parts: list, acc: bool = False):
    """The parts' (t or specific force, gyro or T_pose_imu, saturated) as one, consuming the list; None without
    any."""
    if not parts or any(p is None for p in parts):
        return None
    if acc:
        T_pose_imu = parts[0][1]
        return consume_concat(_columns(parts, 0)), T_pose_imu, consume_concat(_columns(parts, 2))
    return tuple(consume_concat(_columns(parts, i)) for i in range(3))


def _solve_pcap(path: Path, calib: list[BaseStation] | None, devices, frame, cfg_for, progress, res: SourceSolve,
                smooth: bool = True):
    from .pcap import replay_pcap
    t0 = time.perf_counter()
    cap = replay_pcap(path)
    res.read_s = time.perf_counter() - t0
    res.warnings += cap.warnings
    res.duration_s = cap.duration
    res.station_source = "calibration file" if calib is not None else "no calibration file"
    for d in cap.devices.values():
        _solve_capture_device(d, calib, devices, frame, cfg_for, progress, res, smooth)


def _solve_capture_device(d, calib: list[BaseStation] | None, devices, frame, cfg_for, progress, res: SourceSolve,
                          smooth: bool) -> None:
    """One decoded USB stream `d` of a capture, solved whole and appended to res.devices (or a warning)."""
    from .replay import measurements_from_stream
    serial = str((d.config or {}).get("device_serial_number", "") or "")
    if not _wanted(d.name, serial, devices):
        return
    bare = d.config is not None and not d.lh2_sweep and len(d.light_lh1) > 0
    if d.config is None or not (d.lh2_sweep or bare):
        res.warnings.append(f"{d.name}: no device config or no light data in the capture; skipped "
                            "(RF-dongle payloads are decoded from the capture's mode switch on)")
        return
    obj = object_from_config(d.name, d.config, frame)
    if bare:
        got = _bare_pulses(d, obj, cfg_for, calib, res)
        if got is None:
            return
        meas, stations = got
        seen = [stations[0].channel]
    else:
        stations = _capture_stations(d, calib, res)
        meas = measurements_from_stream(d, stations, obj)
        seen = sorted(set(int(c) for c in np.asarray(d.lh2_sweep, float).reshape(-1, 5)[:, 1]))
    res.stations = stations
    if not _has_angles(d.name, meas, stations, seen, res):
        return
    sol = solve_measurements(obj, stations, *meas, cfg_for(stations),
                             progress=(lambda a, b, w, n=d.name: progress(n, a, b, w)) if progress else None)
    imu = _stream_imu(d, frame)
    _add_device(res, DeviceSolve(d.name, serial, obj, sol, _span(meas[0], imu[0] if imu else None),
                                 sorted(int(k) for k in np.unique(meas[1]))), imu, smooth, _stream_acc(d, frame))


def _capture_stations(d, calib: list[BaseStation] | None, res: SourceSolve) -> list[BaseStation]:
    """The calibration file's stations, else the capture's own as device `d` has seen them (stations_from_capture)."""
    if calib is not None:
        return calib
    stations, res.station_source = stations_from_capture(d)
    res.warnings.append(res.station_source)
    return stations


def _stream_pcap(path: Path, calib: list[BaseStation] | None, devices, frame, cfg_for, progress, res: SourceSolve,
                 smooth: bool, sink, segment: tuple | None = None, part_s: float | None = None) -> None:
    """A capture decoded, solved and handed to `sink` part by part, as `_solve_rec` does a recording: every `part_s`
    s of capture time each LH2 device's new sweeps and IMU samples are taken out of its stream (`_RecRun.add_stream`),
    so memory holds a part and a segment, however long the capture. A device with bare light pulses (LH1, LH2
    without syncs) needs its whole stream (the sync slots, the rotor's period): its rows are packed part by part
    (`_Packed`) and solved at the end (`_solve_capture_device`), as is a capture of one part. A capture without a calibration file takes its
    stations from the first part with a device's sweeps (`stations_from_capture`)."""
    from .gzio import LineCounter
    from .pcap import Capture, CaptureFeeder, iter_usbmon, open_capture
    part_s = part_s or PART_S
    chunks, usbdevs, _, p = open_capture(path)
    cap, counter = Capture(p), LineCounter()
    chunks.problems, chunks.counter = cap.warnings, counter
    feeder, runs, t_next, w0 = CaptureFeeder(cap, usbdevs), {}, None, time.perf_counter()
    packed: dict = {}
    res.station_source = "calibration file" if calib is not None else "no calibration file"
    parts = 0
    try:
        for pk in iter_usbmon(chunks, cap.warnings):
            feeder.feed(pk)
            t_next = pk.t + part_s if t_next is None else t_next
            if pk.t >= t_next:
                t_next, parts = pk.t + part_s, parts + 1
                _capture_part(cap, runs, packed, calib, devices, frame, res)
                live = {k: r for k, r in runs.items() if r}
                _solve_pending(live, None, cfg_for, progress, False, counter, path, w0)
                for run in live.values():
                    _stream_run(run, res, smooth, sink, False, segment)
    except OSError as e:
        raise ScanmapError(f"cannot read capture {p}: {e.strerror}") from None
    res.warnings[:0] = cap.warnings
    res.duration_s = cap.duration
    if not parts:           # (one part: read whole, the way a short capture always was)
        res.read_s = time.perf_counter() - w0
        for d in cap.devices.values():
            _solve_capture_device(d, calib, devices, frame, cfg_for, progress, res, smooth)
        return
    _capture_part(cap, runs, packed, calib, devices, frame, res)
    live = {k: r for k, r in runs.items() if r}
    _solve_pending(live, None, cfg_for, progress, True, counter, path, w0)
    for key, d in cap.devices.items():
        run = runs.get(key)
        if run is None:
            if key in packed:
                packed.pop(key).give_back(d, whole=True)
            _solve_capture_device(d, calib, devices, frame, cfg_for, progress, res, smooth)
        elif run and not run.sols and not run.segments:
            _has_angles(run.name, (np.zeros(0),), run.stations, sorted(run.channels), res)
        elif run:
            _stream_run(run, res, smooth, sink, True, segment)
    res.read_s = max(time.perf_counter() - w0 - res.solve_s, 0.0)


def _capture_part(cap, runs: dict, packed: dict, calib: list[BaseStation] | None, devices, frame: str,
                  res: SourceSolve) -> None:
    """Each LH2 device's new data taken out of its stream into its run; a device with sweeps and its config begins
    one (False for a device not wanted: its lists are emptied). Others (no light yet, bare pulses) are packed
    (`_Packed`), to be solved whole at the end."""
    for key, d in cap.devices.items():
        run = runs.get(key)
        if run is None:
            if d.config is None or not d.lh2_sweep:
                packed.setdefault(key, _Packed()).take(d)
                continue
            if key in packed:
                packed.pop(key).give_back(d, whole=False)
            serial = str(d.config.get("device_serial_number", "") or "")
            run = runs[key] = _wanted(d.name, serial, devices) and _RecRun(
                d.name, serial, object_from_config(d.name, d.config, frame), stations=_capture_stations(d, calib, res))
            if run:
                res.stations = run.stations
        if run:
            run.add_stream(d, frame)
        else:
            d.lh2_sweep, d.lh2_sync, d.imu, d.light_lh1, d.rf_packets = [], d.lh2_sync[-KEEP_SYNCS:], [], [], []


def _bare_pulses(d, obj: TrackedObject, cfg_for, calib, res: SourceSolve):
    """(measurements, stations) of a device that reports bare light pulses (report 0x21/0x25, RF raw mode 0),
    or None with a warning: LH1 through its sync pulses (`_lh1_pulses`), else LH2 sweeps recovered without
    sync (`unsynced`)."""
    from .unsynced import measurements_from_bare_pulses
    light = np.asarray(d.light_lh1, float).reshape(-1, 4)
    if np.mean(light[:, 2] >= 2750) > 0.05:     # LH1 sync pulses (3000-6500 ticks): 1 or 2 flashes per sweep
        return _lh1_pulses(d.name, light, obj, calib, res, cfg_for(calib) if calib else None)
    got = measurements_from_bare_pulses(light, obj, cfg_for([BaseStation(0, 0)]))
    if got is None:
        res.warnings.append(f"{d.name}: {len(light)} light pulses without sync that do not repeat like an LH2 "
                            "rotor: nothing to solve; skipped")
        return None
    meas, station, rec = got
    res.station_source = rec.describe()
    note = f"{d.name}: {rec.describe()}"
    if calib is not None:
        note += "; the calibration file's station poses are not used (the sweep phase is unknown)"
    res.warnings.append(note)
    return meas, [station]


def _lh1_pulses(name: str, light: np.ndarray, obj: TrackedObject, calib, res: SourceSolve, cfg: SolverConfig):
    """(measurements, stations) of LH1 pulses with syncs (wired 0x21/0x25 reports, RF raw mode 0), or None
    with a warning. `light` (n,4): host time, raw sensor, length, rise ticks (32-bit wrapping or unwrapped).

    Sweep angles from the syncs (`replay.measurements_from_pulses`), sync slots matched to the calibration
    file's stations by the OOTX ids in the syncs; each hit is put on the host clock through the device's.
    """
    from .imu import device_to_host_time
    from .replay import measurements_from_pulses
    if calib is None:
        res.warnings.append(f"{name}: LH1 light pulses need the base stations' poses: give --calibration "
                            "FILE.json (libsurvive's config of this setup); skipped")
        return None
    ts = light[:, 3].astype(np.int64)
    t_host = device_to_host_time(ts, light[:, 0])      # unwraps 32-bit ticks; pulses a little out of order are fine
    meas, ids = measurements_from_pulses(t_host, light[:, 1], ts, light[:, 2], obj, calib)
    known = {b.id for b in calib}
    if ids:
        res.station_source = "calibration file; LH1 stations by OOTX id " + ", ".join(
            f"slot {k}: {i}{'' if i in known else ' (not in the file)'}" for k, i in sorted(ids.items()))
        return meas, calib
    meas, how = _lh1_slot_order(meas, obj, calib, cfg)
    res.station_source = f"calibration file; no OOTX id decoded: {how}"
    res.warnings.append(f"{name}: {res.station_source}")
    return meas, calib


def _lh1_slot_order(meas, obj: TrackedObject, calib: list[BaseStation], cfg: SolverConfig, probe_s: float = 3.0):
    """Measurements with LH1 sync slots 0/1 on the stations 0/1 or swapped, whichever fits the light
    better over the first `probe_s` seconds (which station flashes first is not in the file; without an
    OOTX frame, e.g. in a short capture, only the residuals tell). Returns (measurements, description)."""
    if len(calib) < 2 or not len(meas[0]) or not np.isin(meas[1], (0, 1)).all():
        return meas, "LH1 sync slot k taken as station k"
    swapped = (meas[0], np.where(meas[1] == 0, 1, np.where(meas[1] == 1, 0, meas[1]))) + tuple(meas[2:])
    probe = meas[0] < meas[0].min() + probe_s
    score = []
    for m in (meas, swapped):
        sol = solve_measurements(obj, calib, *(a[probe] for a in m), cfg)
        rms = sol.rms_rad[sol.valid]
        score.append((sol.valid.mean(), -np.median(rms) if len(rms) else -np.inf))
    k = int(score[1] > score[0])
    return (meas, swapped)[k], (f"LH1 sync slots on stations {'1/0' if k else '0/1'} (the better fit: valid "
                                f"{score[k][0]:.0%} of the first {probe_s:g} s against {score[1 - k][0]:.0%})")


def solve_file(source: str | Path, calibration: str | Path | None = None, devices: list[str] | None = None,
               frame: str = "head", cycle_s: float | None = None, cfg: SolverConfig | None = None,
               progress=None, smooth: bool = True, part_bytes: int = PART_BYTES, sink=None,
               segment: tuple[float, float] | None = None) -> SourceSolve:
    """Solve every device of a recording/capture. `progress(device, done_s, total_s, wall_s)`.

    With `smooth`, a device with an IMU stream gets its light poses fused with the gyro
    (`smooth.smooth_poses`: orientations from the light and the gyro together, positions moved to match).

    Calibration: `calibration`, else SOURCE.json beside the file; a capture may go without one
    (`stations_from_capture`), a recording may not. A recording is read and solved in parts of
    `part_bytes` of text (memory bounded on long recordings; `_solve_rec`).

    `sink(DeviceSolve, (t0, t1))`: the devices' results handed on as they are done instead of held in
    `devices` (left empty): in segments of about two minutes (`_stream_run`: the cycles with t0 <= t < t1 are
    the segment's own, the others its margins; memory stays flat however long the file), a recording's read in
    parts of text, a capture's in parts of `PART_S` of capture time (`_stream_pcap`; a short capture, and a device
    with bare light pulses, solved whole and handed on once, with (-inf, inf)). `segment`: (core, margin) s of those segments (default
    `segment_s()`).
    """
    s = str(source)
    kind = "pcap" if s.startswith("pcap://") or ".pcap" in Path(s).name else "rec"
    path = Path(s.removeprefix("pcap://").split("?", 1)[0])
    calib_path = Path(calibration) if calibration else Path(str(path) + ".json")
    calib = None
    if calib_path.exists():
        calib = load_basestations(calib_path)
    elif calibration or kind == "rec":
        raise ScanmapError(f"base-station calibration not found: {calib_path} (give --calibration FILE.json)")

    def cfg_for(stations):
        base = cfg or SolverConfig()
        from dataclasses import replace
        return replace(base, cycle_s=cycle_s or (base.cycle_s if cfg else default_cycle(stations)))

    res = SourceSolve(path, kind, 0.0, calib or [], "calibration file")
    if kind == "rec":
        _solve_rec(path, calib, devices, frame, cfg_for, progress, res, smooth, part_bytes, sink, segment)
    elif sink:
        _stream_pcap(path, calib, devices, frame, cfg_for, progress, res, smooth, sink, segment)
    else:
        _solve_pcap(path, calib, devices, frame, cfg_for, progress, res, smooth)
    res.solve_s += sum(d.sol.solve_s for d in res.devices)
    if sink:
        while res.devices:
            sink(res.devices.pop(0), (-np.inf, np.inf))
    return res
