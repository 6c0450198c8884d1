"""Solve poses from a libsurvive recording's angles and compare them with its reference poses."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scanmap.errors import ScanmapError

from .basestation import BaseStation
from .model import TrackedObject, object_from_config
from .rec import RecDevice, Recording
from .solver import PoseSolution, SolverConfig, solve_measurements


def stations_for_recording(rec: Recording, calib: list[BaseStation]) -> tuple[list[BaseStation], str]:
    """Base stations with the poses of the recording's own frame where it gives them.

    libsurvive writes the station poses it used (`LH_POSE` lines, or `previous_LH<channel>`
    EXTERNAL_POSE lines in recordings made against external references); the reference poses are
    in that frame, so they take precedence over the poses in the calibration file.
    Returns (stations, description of the pose source).
    """
    out, src = [], []
    for b in calib:
        # LH_POSE lines name LH2 stations by channel in newer recordings, by index in older ones
        keys = [f"previous_LH{b.channel}", f"LH_POSE {b.channel}" if b.gen == 2 else None, f"LH_POSE {b.index}"]
        nb = BaseStation(b.index, b.channel, b.id, b.T_world_lh, b.cal.copy(), b.gen, dict(b.extra))
        key = next((k for k in keys if k and k in rec.lh_poses), None)
        if b.gen == 2 and key == f"LH_POSE {b.index}" and any(f"LH_POSE {o.channel}" in rec.lh_poses for o in calib):
            key = None       # index keys collide with channel keys of other stations: ambiguous
        if key is not None:
            nb.T_world_lh = rec.lh_poses[key]
            src.append(f"LH ch{b.channel}: recording {key}")
        else:
            src.append(f"LH ch{b.channel}: calibration file")
        out.append(nb)
    return out, "; ".join(src)


def measurements_from_recording(rec: Recording, device: str, stations: list[BaseStation], clocks: dict | None = None):
    """(t, lh, sensor, axis, angle) arrays of the device's angle lines (`B` for LH2, `A` for LH1).

    `clocks`: the device's clocks across the parts of a recording read in parts (imu.host_time)."""
    d = rec.devices.get(device)
    if d is None:
        raise ScanmapError(f"device {device!r} not in recording (have: {', '.join(sorted(rec.devices))})")
    B = d.table("B")
    if len(B["t"]):
        ch = B["channel"].astype(np.int64)
        table = np.full(max([b.channel for b in stations] + [0]) + 2, -1)    # channel -> station index
        for i, b in enumerate(stations):
            if b.channel >= 0:
                table[b.channel] = i
        lh = table[np.where((ch >= 0) & (ch < len(table)), ch, -1)]         # (-1: the last entry, unknown)
        m = lh >= 0
        # the device's own 48 MHz time of each hit (on the host clock): the line times lag it by a few
        # ms and come in USB batches, which blurs a moving object's cycle
        from .imu import host_time
        t = host_time(clocks, "B", B["timecode"], B["t"]) if len(B["timecode"]) > 1 or clocks else B["t"]
        return t[m], lh[m], B["sensor"][m].astype(int), B["plane"][m].astype(int), B["angle"][m]
    A = d.table("A")
    if len(A["t"]) == 0 and len(d.table("C")["t"]) and d.config is not None:
        from .model import object_from_config
        others = {}
        for name, od in rec.devices.items():
            if name != device and od.config is not None and od.count("C"):
                oo = object_from_config(name, od.config)
                C2 = od.table("C")
                _, ids = measurements_from_pulses(C2["t"], C2["sensor"], C2["timecode"], C2["length"], oo, stations)
                if ids:
                    others = ids
                    break
        C = d.table("C")
        from .imu import host_time
        m5, _ = measurements_from_pulses(host_time(clocks, "C", C["timecode"], C["t"]), C["sensor"], C["timecode"],
                                         C["length"], object_from_config(device, d.config), stations, others)
        return m5
    if len(A["t"]):
        by_idx = {b.index: i for i, b in enumerate(stations)}
        lh = np.array([by_idx.get(int(c), -1) for c in A["lh"]])
        m = lh >= 0
        return A["t"][m], lh[m], A["sensor"][m].astype(int), A["acode"][m].astype(int) & 1, A["angle"][m]
    return (np.zeros(0),) * 5


def measurements_from_pulses(t_host: np.ndarray, sensor_raw: np.ndarray, timestamp: np.ndarray,
                             length: np.ndarray, obj: TrackedObject, stations: list[BaseStation],
                             slot_ids: dict[int, int] | None = None):
    """(t, lh, sensor, axis, angle) from raw LH1 pulses (rec `C` lines or USB 0x25/0x21 reports).

    `timestamp`: rise ticks, 32-bit wrapping or unwrapped; the pulses are put in the device clock's order
    (USB and RF deliver them a little out of it). Sync slots are matched to stations by the OOTX ids
    decoded from the pulses themselves, else by `slot_ids` (e.g. decoded from another device of the
    same recording), else slot k -> station k. Returns the five arrays and the slot -> id mapping used.
    """
    from .lh1 import PulseProcessor, length_offset
    ts = np.asarray(timestamp, np.int64)
    if len(ts):
        step = np.diff(ts)
        ts = ts[0] + np.r_[0, np.cumsum(np.where(step < -(1 << 31), step + (1 << 32), step))]
    order = np.argsort(ts, kind="stable")
    ts = ts[order]
    sens = obj.map_raw_sensors(np.asarray(sensor_raw, int)[order])
    ln = np.asarray(length, np.int64)[order]
    pp = PulseProcessor(length_offset(ts, ln))
    t_of = {}
    for th, s, a, b in zip(np.asarray(t_host, float)[order], sens, ts, ln):
        pp.push(int(s), int(a), int(b))
        t_of[int(a)] = th
    ids = pp.slot_ids() or dict(slot_ids or {})
    by_id = {b.id: i for i, b in enumerate(stations)}
    slot_to_lh = {s: by_id[i] for s, i in ids.items() if i in by_id}
    for s in (0, 1):
        slot_to_lh.setdefault(s, s if s < len(stations) and s not in slot_to_lh.values() else -1)
    if not pp.out:
        return (np.zeros(0),) * 5, ids
    o = np.asarray(pp.out, float)
    lh = np.array([slot_to_lh.get(int(k), -1) for k in o[:, 0]])
    t = np.array([t_of.get(int(tc), np.nan) for tc in o[:, 4]])
    m = (lh >= 0) & (o[:, 1] >= 0) & np.isfinite(t)
    return (t[m], lh[m], o[m, 1].astype(int), o[m, 2].astype(int), o[m, 3]), ids


def ootx_from_recording(rec: Recording) -> dict[int, "OotxFrame"]:
    """Base-station calibration decoded from the OOTX bits of a recording's LH2 sync (`Y`) lines."""
    from .ootx import OotxDecoder
    frames = {}
    for d in rec.devices.values():
        Y = d.table("Y")
        for ch in np.unique(Y["channel"]).astype(int):
            if ch in frames:
                continue
            dec = OotxDecoder()
            for b in Y["ootx"][Y["channel"] == ch]:
                dec.push(int(b))
            if dec.frames:
                frames[ch] = dec.frames[-1]
    return frames


def measurements_from_stream(stream, stations: list[BaseStation], obj: TrackedObject, clocks: dict | None = None):
    """(t, lh, sensor, axis, angle) of a decoded USB stream's LH2 sweeps.

    t: each hit's own 48 MHz time put on the host/capture clock (`imu.RunningClock`), as the recordings' are:
    the reports' arrival times lag it by the link's delay, which over RF is 0-47 ms and varies with the light
    queued in the tracker (tracker-lh-move.pcap.gz), so a moving device's cycle would mix sweeps of different
    times. `clocks`: a dict kept across the calls of one stream read in parts (live, or a capture streamed), else
    the stream's sweeps are mapped as a whole. Raw sensor ids are mapped to model indices with the channelMap.
    """
    from . import lh2
    from .imu import RunningClock
    sync = np.asarray(stream.lh2_sync, float).reshape(-1, 5)
    sw = np.asarray(stream.lh2_sweep, float).reshape(-1, 5)
    if len(sw):
        clock = RunningClock() if clocks is None else clocks.setdefault("sweep", RunningClock())
        sw[:, 0] = clock.map(np.array([e[3] for e in stream.lh2_sweep], np.int64), sw[:, 0])
    by_ch = {b.channel: i for i, b in enumerate(stations)}
    out = [[] for _ in range(5)]
    for ch, k in by_ch.items():
        ys = np.unique(sync[sync[:, 1] == ch, 2])
        m = sw[:, 1] == ch
        if len(ys) == 0 or not m.any():
            continue
        ticks = sw[m, 3]
        j = np.searchsorted(ys, ticks) - 1
        ok = (j >= 0) & (ticks - ys[np.maximum(j, 0)] < lh2.TICK_HZ / lh2.CHANNEL_HZ[ch])
        plane, ang = lh2.sweep_angle(ticks[ok] - ys[j[ok]], ch)
        sensor = obj.map_raw_sensors(sw[m, 2][ok])
        for lst, v in zip(out, (sw[m, 0][ok], np.full(ok.sum(), k), sensor, plane, ang)):
            lst.append(v)
    if not out[0]:
        return (np.zeros(0),) * 5
    return tuple(np.concatenate(v) for v in out)


def solve_stream(stream, stations: list[BaseStation], cfg: SolverConfig | None = None,
                 frame: str = "head") -> tuple[TrackedObject, PoseSolution]:
    """Poses of a device decoded from USB (live or a capture): its config and LH2 sweeps."""
    if stream.config is None:
        raise ScanmapError(f"{stream.name}: no device config in the stream (feature report 0x11 not seen)")
    obj = object_from_config(stream.name, stream.config, frame)
    return obj, solve_measurements(obj, stations, *measurements_from_stream(stream, stations, obj), cfg)


def solve_recording_device(rec: Recording, device: str, stations: list[BaseStation],
                           cfg: SolverConfig | None = None, frame: str = "head") -> tuple[TrackedObject, PoseSolution]:
    d = rec.devices.get(device)
    if d is None or d.config is None:
        raise ScanmapError(f"device {device!r} has no CONFIG line in {rec.path.name}")
    obj = object_from_config(device, d.config, frame)
    t, lh, s, ax, ang = measurements_from_recording(rec, device, stations)
    if cfg is None:
        cfg = SolverConfig(cycle_s=0.02 if all(b.gen == 2 for b in stations) else 1 / 30)
    return obj, solve_measurements(obj, stations, t, lh, s, ax, ang, cfg)


def _unique_times(t_ref: np.ndarray, T_ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The last reference sample of each time (libsurvive repeats time stamps, several lines a batch), in time order."""
    t_ref = np.asarray(t_ref, float)
    _, last = np.unique(t_ref[::-1], return_index=True)
    keep = len(t_ref) - 1 - last
    keep = keep[np.argsort(t_ref[keep], kind="stable")]
    return t_ref[keep], np.asarray(T_ref)[keep]


def reference_device_times(dev: RecDevice, t_ref: np.ndarray, clocks: dict | None = None) -> np.ndarray:
    """(n,) the times of a device's reference poses (line times `t_ref`) on the device's own clock.

    libsurvive writes a pose right after the data line (sync, sweep, angle or IMU sample) whose
    arrival triggered it, with that line's host time, i.e. a few ms (USB, batching) after the device
    took the data. Solved poses carry the device's time of their light (`device_to_host_time`), so
    a comparison puts the reference on that clock too: each sample takes the device time of the data
    line at its host time (the latest if several). Samples at no data line's time keep theirs.
    """
    from .imu import host_time
    t_ref = np.asarray(t_ref, float)
    line, dev_t = [], []
    for op in ("Y", "B", "A", "i"):
        tab = dev.table(op)
        if "timecode" not in tab:
            continue
        ok = np.isfinite(tab["timecode"]) & (tab["timecode"] >= 0) & (tab["timecode"] < 2.0 ** 32)
        if ok.sum() > 1:                                  # a damaged line's timecode maps nothing
            line.append(tab["t"][ok])
            dev_t.append(host_time(clocks, ("ref", op), tab["timecode"][ok], tab["t"][ok]))
    if not line:
        return t_ref.copy()
    line, dev_t = np.concatenate(line), np.concatenate(dev_t)
    o = np.lexsort((dev_t, line))
    line, dev_t = line[o], dev_t[o]
    j = np.searchsorted(line, t_ref, side="right") - 1
    jc = np.maximum(j, 0)
    same = (j >= 0) & (np.abs(line[jc] - t_ref) < 2e-6)      # the recording's times have 1 us steps
    return np.where(same, dev_t[jc], t_ref)


def reference_lag(sol: PoseSolution, t_ref: np.ndarray, T_ref: np.ndarray, min_speed: float = 0.3,
                  min_samples: int = 10) -> float:
    """Median time (s) by which the reference trails the solved poses where they move faster than `min_speed` m/s.

    From the reference's position error along the solved velocity (error / speed); NaN with fewer than
    `min_samples` such poses. A filter lag or a late time stamp shows as a positive value at every speed.
    """
    from scanmap.geometry import interpolate_poses
    t_ref, T_ref = _unique_times(t_ref, T_ref)
    v = np.flatnonzero(sol.valid)
    v = v[(sol.t[v] > t_ref[0]) & (sol.t[v] < t_ref[-1])] if len(t_ref) > 1 else v[:0]
    if len(v) < 3:
        return float("nan")
    t, p = sol.t[v], sol.T_world_obj[v][:, :3, 3]
    vel = np.gradient(p, t, axis=0)
    speed = np.linalg.norm(vel, axis=1)
    fast = speed > min_speed
    if fast.sum() < min_samples:
        return float("nan")
    d = interpolate_poses(t_ref, T_ref, t[fast])[:, :3, 3] - p[fast]
    return float(-np.median(np.sum(d * vel[fast], axis=1) / speed[fast] ** 2))


@dataclass
class Comparison:
    n: int
    median_mm: float
    p95_mm: float
    max_mm: float
    median_deg: float
    settle_s: float
    t_start: float


def compare_to_reference(sol: PoseSolution, t_ref: np.ndarray, T_ref: np.ndarray,
                         settle_s: float = 1.0, max_gap: float = 0.05) -> Comparison:
    """Position/rotation errors of valid solved poses against the reference interpolated in time.

    Poses within `settle_s` of the first valid solved pose, and those not bracketed by reference
    samples less than `max_gap` apart, are left out.
    """
    from scanmap.geometry import interpolate_poses, pose_error
    t_ref, T_ref = _unique_times(t_ref, T_ref)
    v = np.flatnonzero(sol.valid)
    if len(v) == 0 or len(t_ref) < 2:
        return Comparison(0, np.nan, np.nan, np.nan, np.nan, settle_s, np.nan)
    t0 = sol.t[v[0]] + settle_s
    v = v[sol.t[v] >= t0]
    k = np.searchsorted(t_ref, sol.t[v])
    inside = (k > 0) & (k < len(t_ref))
    v, k = v[inside], k[inside]
    near = (t_ref[k] - t_ref[k - 1]) <= max_gap
    v = v[near]
    if len(v) == 0:
        return Comparison(0, np.nan, np.nan, np.nan, np.nan, settle_s, t0)
    T_i = interpolate_poses(t_ref, T_ref, sol.t[v])
    dist, ang = pose_error(T_i, sol.T_world_obj[v])
    dmm = dist * 1000
    return Comparison(len(v), float(np.median(dmm)), float(np.percentile(dmm, 95)), float(dmm.max()),
                      float(np.degrees(np.median(ang))), settle_s, t0)


def reference_residuals(obj: TrackedObject, stations: list[BaseStation], meas, t_ref: np.ndarray,
                        T_ref: np.ndarray, cycle_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-cycle rms angle residual (rad) of the light data under the *reference* poses.

    Evidence for when the reference, not the solver, is off: a reference pose that the sweep
    angles contradict has a large residual where the solved pose's is small.
    Returns (t (n,), rms (n,)) with NaN where no reference brackets the cycle.
    """
    from scanmap.geometry import interpolate_poses
    from scipy.spatial.transform import Rotation
    from .solver import CycleProblem, CycleSolver, cycle_bounds
    cs = CycleSolver(obj, stations, SolverConfig(cycle_s=cycle_s))
    t, lh, s, ax, ang = cs.filter(*meas)
    t_ref, T_ref = _unique_times(t_ref, T_ref)
    starts = cycle_bounds(t, cycle_s)
    ends = np.r_[starts[1:], len(t)]
    tc = np.array([np.median(t[a:b]) for a, b in zip(starts, ends)])
    inside = (tc > t_ref[0]) & (tc < t_ref[-1]) if len(t_ref) > 1 else np.zeros(len(tc), bool)
    rms = np.full(len(tc), np.nan)
    if not inside.any():
        return tc, rms
    Ti = interpolate_poses(t_ref, T_ref, tc[inside])
    for j, i in enumerate(np.flatnonzero(inside)):
        a, b = starts[i], ends[i]
        prob = CycleProblem(obj, stations, lh[a:b], s[a:b], ax[a:b], ang[a:b], cs.arrays)
        x = np.r_[Rotation.from_matrix(Ti[j][:3, :3]).as_rotvec(), Ti[j][:3, 3]]
        rms[i] = float(np.sqrt(np.mean(prob.residual(x) ** 2)))
    return tc, rms


def after_clipping(t_imu: np.ndarray, clipped: np.ndarray, t: np.ndarray, before_s: float = 0.05,
                   after_s: float = 0.5) -> np.ndarray:
    """(m,) bool: the times `t` (m,) from `before_s` before to `after_s` after an IMU sample (times `t_imu` (n,))
    at full scale (`clipped` (n,) bool).

    Where libsurvive's references leave the light (its filter integrates the accelerometer and gyro, use-imu):
    haagh KN1's three large episodes (to 274 mm) and index-yank's departure at 4.0 s start at such samples
    (Index controllers' 8 g and 2000 deg/s, the Index HMD's 4 g), and there the reference misfits the sweeps
    by 19-22 mrad (median) against 1.5-2.2 elsewhere.
    """
    c = np.sort(np.asarray(t_imu, float)[np.asarray(clipped, bool)])
    t = np.asarray(t, float)
    if not len(c):
        return np.zeros(len(t), bool)
    j = np.searchsorted(c, t + before_s, side="right") - 1          # last clipped sample at or before t + before
    return (j >= 0) & (t - c[np.maximum(j, 0)] <= after_s)


def solvable_devices(path, calibration=None):
    """(recording, stations, their pose source, [(name, RecDevice)]) of a `.rec.gz`: the devices with a config
    and light data, with the base stations of the calibration file (`calibration`, else PATH.json) in the
    recording's own frame (stations_for_recording)."""
    from pathlib import Path
    from .basestation import load_basestations
    from .rec import read_rec
    rec = read_rec(path)
    stations, src = stations_for_recording(rec, load_basestations(str(calibration or str(Path(path)) + ".json")))
    devs = [(n, d) for n, d in sorted(rec.devices.items())
            if d.config is not None and (d.count("B") or d.count("A") or d.count("C"))]
    return rec, stations, src, devs
