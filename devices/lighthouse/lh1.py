"""Lighthouse 1.0 sweep model: angles of points seen by a base station, and ticks -> angle.

Model per libsurvive's survive_reproject.c (facts only): a rotor sweeping a plane, corrected by the
per-axis `phase`, `tilt`, `curve` and `gibbous` terms. Axis 0 sweeps x, axis 1 sweeps y; the
station looks along -z of its frame.
"""
from __future__ import annotations

import numpy as np

TICK_HZ = 48e6
SWEEP_TICKS = 400000.0           # 48 MHz ticks per half rotor turn (60 Hz rotors): one sweep window


def _sweep_terms(p_lh: np.ndarray, cal_rows: np.ndarray, axis):
    """The calibration terms (5 of (n,)) of each point's axis, the axis-1 mask (n,), and the point in the
    sweep's frame: a (n,) along the swept axis, o (n,) along the other, Z (n,) towards the station."""
    p_lh = np.asarray(p_lh, float)
    axis = np.broadcast_to(np.asarray(axis), p_lh.shape[:1])
    c = np.broadcast_to(np.asarray(cal_rows, float), (len(p_lh), 7))
    X, Y, Z = p_lh[:, 0], p_lh[:, 1], -p_lh[:, 2]
    ax1 = axis == 1
    return tuple(c[:, i] for i in range(5)), ax1, np.where(ax1, Y, X), np.where(ax1, X, Y), Z


def reproject_axis(p_lh: np.ndarray, cal_rows: np.ndarray, axis: np.ndarray | int) -> np.ndarray:
    """Sweep angle (rad) of points `p_lh` (n,3) on `axis` (n,) or scalar 0/1.

    `cal_rows` (n,7) or (7,): the calibration row of that axis for each point (CAL_FIELDS order).
    """
    (phase, tilt, curve, gibpha, gibmag), ax1, a, o, Z = _sweep_terms(p_lh, cal_rows, axis)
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


SYNC_MIN_LENGTH = 2750           # ticks: shorter pulses are sweeps (libsurvive's threshold)
SYNC_CLUSTER_TICKS = 3000        # sensors see one sync flash within this window (a Tracker's rise up to 2400 apart)
FLASH_END_TICKS = 300            # the pulses of one sync flash end within ~80 ticks of each other
SLAVE_GAP = (15000, 25000)       # ticks from the first station's sync to the second's


def length_offset(rise: np.ndarray, length: np.ndarray) -> float:
    """How much longer than nominal (3000 + 500 code ticks) a device's sync flashes are: the median
    deviation of the flashes' lengths (first rise to last fall of the pulses of one flash, as
    `PulseProcessor` measures them) from the nearest nominal length; 0 with fewer than 20 flashes.
    Wired trackers run ~+50..100 ticks, the RF dongle ~+80 (libsurvive's observation). Subtracted
    before `sync_code`, it centres the codes' 500-tick bins on the device's own lengths."""
    rise, length = np.asarray(rise, np.int64), np.asarray(length, np.int64)
    s = (length >= SYNC_MIN_LENGTH) & (length < 6750)
    o = np.argsort(rise[s], kind="stable")
    r, e = rise[s][o], (rise + length)[s][o]
    if len(r) < 20:
        return 0.0
    first = np.r_[True, np.diff(r) > SYNC_CLUSTER_TICKS]
    start = r[first]
    end = np.maximum.reduceat(e, np.flatnonzero(first))
    return float(np.median((end - start - 3000 + 250) % 500 - 250))


def sync_code(length_ticks) -> tuple[int, int, int]:
    """(skip, data, axis) of one sync pulse length (nominal 3000 + axis*500 + data*1000 + skip*2000).

    Measured lengths run up to ~100 ticks long, so the code is (length - 2750) // 500 (libsurvive's
    offset); (length - 2501) / 500 misreads a 5049-tick skip pulse as code 5.
    """
    code = max(0, (int(length_ticks) - SYNC_MIN_LENGTH) // 500)
    return (code >> 2) & 1, (code >> 1) & 1, code & 1


class PulseProcessor:
    """Turns raw LH1 light pulses (sensor, start timestamp, length; 48 MHz) into sweep angles.

    Sync flashes seen by several sensors are merged; the sync right after a cycle start is slot 0,
    the one ~20000 ticks later slot 1. The station whose sync says skip=0 sweeps next: a sweep
    hit's angle is (hit centre - that sync's start) * pi / 400000 - pi / 2. Each slot's data bits
    feed an OOTX decoder so slots can be matched to base stations by their ids.
    """

    def __init__(self, length_offset: float = 0.0):
        from .ootx import OotxDecoder
        self.length_offset = length_offset          # see `length_offset`
        self.ootx = {0: OotxDecoder(), 1: OotxDecoder()}
        self._cluster: list[tuple[int, int]] = []      # (timestamp, length)
        self._last_sync_start: int | None = None
        self._sweeper: tuple[int, int, int] | None = None   # (slot, axis, start)
        self.out: list[tuple[int, int, int, float, int]] = []  # (slot, sensor, axis, angle, timecode)
        self.syncs = 0
        self._flash_end: int | None = None

    def _close_cluster(self) -> None:
        if not self._cluster:
            return
        # a sensor lit late sees a shortened pulse; the flash ends at the same time for all
        start = min(ts for ts, _ in self._cluster)
        self._flash_end = max(ts + ln for ts, ln in self._cluster)
        length = self._flash_end - start
        self._cluster = []
        self.syncs += 1
        # slot by phase in the 400000-tick cycle of the last first-slot sync, so that a missed
        # first sync does not turn the second station's into a first
        slot = 0
        if self._last_sync_start is not None:
            phase = (start - self._last_sync_start) % SWEEP_TICKS
            if SLAVE_GAP[0] <= phase <= SLAVE_GAP[1]:
                slot = 1
        if slot == 0:
            self._last_sync_start = start
        skip, data, axis = sync_code(length - self.length_offset)
        self.ootx[slot].push(data)
        if slot == 0:
            self._sweeper = None
        if not skip:
            self._sweeper = (slot, axis, start)

    def push(self, sensor: int, timestamp: int, length: int) -> None:
        if length >= SYNC_MIN_LENGTH:
            if self._cluster and abs(timestamp - self._cluster[0][0]) > SYNC_CLUSTER_TICKS:
                self._close_cluster()
            self._cluster.append((timestamp, length))
            return
        self._close_cluster()
        if self._flash_end is not None and abs(timestamp + length - self._flash_end) < FLASH_END_TICKS:
            return       # a sensor lit late by the flash: shorter than a sync, ends with it; not a sweep hit
        if self._sweeper is None:
            return
        slot, axis, start = self._sweeper
        ticks = timestamp + length / 2.0 - start
        if 0 < ticks < SWEEP_TICKS:
            self.out.append((slot, sensor, axis, float(sweep_angle(ticks)), timestamp))

    def slot_ids(self) -> dict[int, int]:
        """Base-station id decoded per slot (only slots whose OOTX frame came through)."""
        return {s: d.frames[-1].fields.get("id") for s, d in self.ootx.items() if d.frames}


def reproject_axis_grad(p_lh: np.ndarray, cal_rows: np.ndarray, axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(angle (n,), d angle / d p_lh (n,3)): `reproject_axis` and its analytic gradient."""
    (phase, tilt, curve, gibpha, gibmag), ax1, a, o, Z = _sweep_terms(p_lh, cal_rows, axis)
    sgn = np.where(ax1, -1.0, 1.0)
    # gradients with respect to (a, o, Z), mapped back to (X, Y, Z) at the end
    az2 = a * a + Z * Z
    ang = np.pi / 2.0 - sgn * np.arctan2(a, Z) - phase
    g_a = -sgn * Z / az2
    g_z = sgn * a / az2
    g_o = np.zeros_like(a)
    mag = np.sqrt(az2)
    q_raw = tilt * o / mag
    inside = np.abs(q_raw) < 1
    q = np.clip(q_raw, -1, 1)
    dq = np.where(inside, 1.0 / np.sqrt(np.where(inside, 1 - q * q, 1.0)), 0.0)
    # d(o / mag): (1/mag) do - o a / mag^3 da - o Z / mag^3 dZ
    g_a += dq * tilt * o * a / mag ** 3
    g_z += dq * tilt * o * Z / mag ** 3
    g_o -= dq * tilt / mag
    ang = ang - np.arcsin(q)
    k = 1.0 + np.sin(gibpha + ang) * gibmag
    ang = ang - np.cos(gibpha + ang) * gibmag
    g_a, g_o, g_z = g_a * k, g_o * k, g_z * k
    oz2 = o * o + Z * Z
    e = np.arctan2(o, Z)
    ang = ang + curve * e ** 2
    g_o += curve * 2 * e * Z / oz2
    g_z -= curve * 2 * e * o / oz2
    gx = np.where(ax1, g_o, g_a)
    gy = np.where(ax1, g_a, g_o)
    return ang - np.pi / 2.0, np.stack([gx, gy, -g_z], 1)
