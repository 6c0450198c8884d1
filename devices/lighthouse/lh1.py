"""Lighthouse 1.0 sweep model: angles of points seen by a base station, and ticks -> angle.

Model per libsurvive's survive_reproject.c (facts only): a rotor sweeping a plane, corrected by the
per-axis `phase`, `tilt`, `curve` and `gibbous` terms. Axis 0 sweeps x, axis 1 sweeps y; the
station looks along -z of its frame.
"""
from __future__ import annotations

import numpy as np

TICK_HZ = 48e6
SWEEP_TICKS = 400000.0           # 48 MHz ticks per half rotor turn (60 Hz rotors)


def reproject_axis(p_lh: np.ndarray, cal_rows: np.ndarray, axis: np.ndarray | int) -> np.ndarray:
    """Sweep angle (rad) of points `p_lh` (n,3) on `axis` (n,) or scalar 0/1.

    `cal_rows` (n,7) or (7,): the calibration row of that axis for each point (CAL_FIELDS order).
    """
    p_lh = np.asarray(p_lh, float)
    axis = np.broadcast_to(np.asarray(axis), p_lh.shape[:1])
    c = np.broadcast_to(np.asarray(cal_rows, float), (len(p_lh), 7))
    phase, tilt, curve, gibpha, gibmag = (c[:, i] for i in range(5))
    X, Y, Z = p_lh[:, 0], p_lh[:, 1], -p_lh[:, 2]
    ax1 = axis == 1
    a = np.where(ax1, Y, X)            # value along the swept axis
    o = np.where(ax1, X, Y)            # the other axis
    ang = np.pi / 2.0 - np.where(ax1, -1.0, 1.0) * np.arctan2(a, Z)
    mag = np.hypot(a, Z)
    ang = ang - phase
    ang = ang - np.arcsin(np.clip(tilt * o / mag, -1, 1))
    ang = ang - np.cos(gibpha + ang) * gibmag
    ang = ang + curve * np.arctan2(o, Z) ** 2
    return ang - np.pi / 2.0


def reproject(p_lh: np.ndarray, cal: np.ndarray) -> np.ndarray:
    """Both axis angles (n,2) of points (n,3); cal (2,7)."""
    return np.stack([reproject_axis(p_lh, cal[0], 0), reproject_axis(p_lh, cal[1], 1)], axis=1)


def sweep_angle(ticks_since_sync: np.ndarray) -> np.ndarray:
    """Angle (rad) of a hit `ticks_since_sync` 48 MHz ticks after the sync pulse."""
    return np.asarray(ticks_since_sync, float) * (np.pi / SWEEP_TICKS) - np.pi / 2.0


def decode_sync_length(length_ticks: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(skip, data, axis) bits of sync pulses from their length in 48 MHz ticks."""
    code = (np.asarray(length_ticks, np.int64) - 2501) // 500
    return (code >> 2) & 1, (code >> 1) & 1, code & 1
