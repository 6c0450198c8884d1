"""Solve poses from a libsurvive recording's angles and compare them with its reference poses."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scanmap.errors import ScanmapError

from .basestation import BaseStation
from .model import TrackedObject, object_from_config
from .rec import Recording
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
        key_lh2 = f"previous_LH{b.channel}"
        key_idx = f"LH_POSE {b.channel if b.gen == 2 else b.index}"
        nb = BaseStation(b.index, b.channel, b.id, b.T_world_lh, b.cal.copy(), b.gen, dict(b.extra))
        if key_lh2 in rec.lh_poses:
            nb.T_world_lh = rec.lh_poses[key_lh2]
            src.append(f"LH ch{b.channel}: recording {key_lh2}")
        elif key_idx in rec.lh_poses:
            nb.T_world_lh = rec.lh_poses[key_idx]
            src.append(f"LH ch{b.channel}: recording {key_idx}")
        else:
            src.append(f"LH ch{b.channel}: calibration file")
        out.append(nb)
    return out, "; ".join(src)


def measurements_from_recording(rec: Recording, device: str, stations: list[BaseStation]):
    """(t, lh, sensor, axis, angle) arrays of the device's angle lines (`B` for LH2, `A` for LH1)."""
    d = rec.devices.get(device)
    if d is None:
        raise ScanmapError(f"device {device!r} not in recording (have: {', '.join(sorted(rec.devices))})")
    B = d.table("B")
    if len(B["t"]):
        by_ch = {b.channel: i for i, b in enumerate(stations)}
        lh = np.array([by_ch.get(int(c), -1) for c in B["channel"]])
        m = lh >= 0
        return B["t"][m], lh[m], B["sensor"][m].astype(int), B["plane"][m].astype(int), B["angle"][m]
    A = d.table("A")
    if len(A["t"]):
        by_idx = {b.index: i for i, b in enumerate(stations)}
        lh = np.array([by_idx.get(int(c), -1) for c in A["lh"]])
        m = lh >= 0
        return A["t"][m], lh[m], A["sensor"][m].astype(int), A["acode"][m].astype(int) & 1, A["angle"][m]
    return (np.zeros(0),) * 5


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
    # references repeat time stamps (several lines a batch): keep the last sample of each time
    t_ref = np.asarray(t_ref, float)
    _, last = np.unique(t_ref[::-1], return_index=True)
    keep = np.sort(len(t_ref) - 1 - last)
    t_ref, T_ref = t_ref[keep], np.asarray(T_ref)[keep]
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
