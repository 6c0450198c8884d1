"""Lighthouse 2.0 sweeps seen by a device that reports bare light pulses, with no sync to measure from.

A first-generation tracker (28de:2022) in front of an LH2 base station reports every laser crossing
as a plain pulse (report 0x21: sensor, start tick, length) and never a sync: an LH2 station has no
sync flash, and the time of its rotor turn is coded into the laser's modulation, which such a device
does not decode. libsurvive hands these pulses to its LH1 decoder, which waits for sync pulses.

What the pulses still give:
- the rotor period: every sensor is crossed twice per turn, by the two tilted planes, so the hits
  of one sensor repeat with the period of the station's channel (48 MHz / 50-54 Hz);
- the two angles of each crossing, up to one unknown phase: the turn's start (sync) time. A phase
  shift turns every point about the rotor axis by the same angle, so with the ideal sweep model
  (no calibration: it travels in the modulation too) and one station it is a choice of world frame,
  not an error: the phase is fixed so that the device's mean azimuth over the recording is straight
  ahead of the station. The period is fitted to the data, so a device that keeps turning about the
  station the whole recording has that drift taken for the clock's (documented in `recover_sweeps`).
- which of a sensor's two crossings is the first plane: the short gap between them is plane 0 ->
  plane 1 below about 40 deg of elevation, the other way above; both are tried on a sample of
  cycles and the one the poses fit is kept.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import lh2
from .basestation import BaseStation

TICK_HZ = 48e6
_PERIOD_MIN, _PERIOD_MAX = TICK_HZ / 56.0, TICK_HZ / 49.0    # LH2 rotors turn at 50-54 Hz
_CHANNEL_TOL = 3e-4                                          # 300 ppm (channels are >= 2000 ppm apart)


@dataclass
class SweepRecovery:
    """The rotor period and phase found in bare pulses (see the module docstring)."""
    channel: int                 # LH2 channel (0-based) whose rotor frequency the period matches
    period_ticks: float          # fitted from the data
    sync0_ticks: float           # the start of a turn (device ticks, unwrapped)
    ppm_off: float               # fitted period against the channel's nominal one
    pairs: int                   # crossing pairs the fit used

    def describe(self) -> str:
        return (f"LH2 sweeps without sync (base station ch{self.channel}, period {self.period_ticks:.1f} ticks, "
                f"{self.ppm_off:+.0f} ppm from nominal; world = station frame, azimuth fixed by the mean "
                f"direction to the device; ideal sweep model)")


def unwrap_ticks(ts: np.ndarray) -> np.ndarray:
    """32-bit wrapping device ticks (n,) in arrival order -> monotone-ish int64 (small reorderings kept)."""
    ts = np.asarray(ts, np.int64)
    if len(ts) == 0:
        return ts
    d = np.diff(ts)
    d = np.where(d < -(1 << 31), d + (1 << 32), np.where(d > (1 << 31), d - (1 << 32), d))
    return ts[0] + np.r_[0, np.cumsum(d)]


def _pairs(t: np.ndarray, sensor: np.ndarray, period: float | None):
    """(first index, second index, turn length) of consecutive crossings of one sensor less than half a
    turn apart. With `period` None, only pairs whose sensor is crossed again one LH2 turn after the
    first (to measure the period: turn length = that interval); else every pair with a gap under half
    of `period`. Indices into `t` (n,), which is sorted."""
    order = np.lexsort((t, sensor))
    ts, ss = t[order], sensor[order]
    g = np.diff(ts)
    i = np.arange(max(len(ts) - 1, 0))
    ok = ss[1:] == ss[:-1]
    if period is not None:
        ok &= (g > 0.05 * period) & (g < 0.5 * period)
        return order[i[ok]], order[i[ok] + 1], np.full(int(ok.sum()), period)
    # i, i+1 a pair and i+2 the sensor's next crossing of the first plane, one turn after i
    d2 = ts[2:] - ts[:-2] if len(ts) > 2 else np.zeros(0)
    ok = ok[:-1] & ok[1:] if len(ts) > 2 else np.zeros(0, bool)
    ok &= (d2 >= _PERIOD_MIN) & (d2 <= _PERIOD_MAX) & (g[:-1] > 0.05 * d2) & (g[:-1] < 0.5 * d2)
    return order[i[:len(ok)][ok]], order[i[:len(ok)][ok] + 1], d2[ok]


def recover_sweeps(t_ticks: np.ndarray, sensor: np.ndarray, min_pairs: int = 50) -> SweepRecovery | None:
    """Rotor period and phase from the crossing times `t_ticks` (n,) (unwrapped, pulse centres) of
    `sensor` (n,) ids. None when the pulses do not repeat like an LH2 rotor.

    The midpoint of a sensor's two crossings in a turn sits at sync + P/2 + (its azimuth term). A line
    fitted through all midpoints against their turn number gives P (slope) and the sync (intercept);
    the azimuth terms average into the intercept, which is the gauge the module docstring describes.
    Midpoints more than 0.15 turn off the line (reflections, another station) are left out and the
    line refitted. A device that turns about the station all recording long biases P by its mean
    azimuth rate; `ppm_off` shows it (base-station and device crystals are tens of ppm apart).
    """
    t = np.asarray(t_ticks, float)
    sensor = np.asarray(sensor, int)
    a, b, d2 = _pairs(t, sensor, None)
    if len(a) < min_pairs:
        return None
    p0 = float(np.median(d2))
    k = int(np.argmin(np.abs(TICK_HZ / lh2.CHANNEL_HZ - p0)))
    nominal = TICK_HZ / lh2.CHANNEL_HZ[k]
    if abs(p0 / nominal - 1) > 3e-3:                 # a coarse median: the fit below settles it
        return None
    a, b, _ = _pairs(t, sensor, nominal)
    mid = 0.5 * (t[a] + t[b])
    order = np.argsort(mid)
    mid, a, b = mid[order], a[order], b[order]
    # turn numbers by steps between successive midpoints: no drift accumulates from the nominal period
    n = np.r_[0, np.cumsum(np.rint(np.diff(mid) / nominal))]
    keep = np.ones(len(mid), bool)
    for _ in range(3):
        if keep.sum() < min_pairs:
            return None
        P, c = np.polyfit(n[keep], mid[keep], 1)
        keep = np.abs(mid - (c + P * n)) < 0.15 * P
    if abs(P / nominal - 1) > _CHANNEL_TOL:
        return None
    return SweepRecovery(k, float(P), float(c - 0.5 * P), float((P / nominal - 1) * 1e6), int(keep.sum()))


def sweep_angles(t_ticks: np.ndarray, rec: SweepRecovery, flipped: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(plane (n,), angle (n,) rad) of crossings at `t_ticks` under the recovered phase, in the
    convention of `lh2.sweep_angle`. `flipped`: the other plane order (the short gap is plane 1 -> 0),
    i.e. the sync half a turn later."""
    sync = rec.sync0_ticks + (0.5 * rec.period_ticks if flipped else 0.0)
    ph = 2.0 * np.pi * np.mod(np.asarray(t_ticks, float) - sync, rec.period_ticks) / rec.period_ticks
    plane = (ph >= np.pi).astype(int)
    return plane, ph - np.where(plane == 1, 4.0 * np.pi / 3.0, 2.0 * np.pi / 3.0)


def station_for(rec: SweepRecovery) -> BaseStation:
    """The one station of a recovered sweep: the world frame, ideal model (no calibration received)."""
    return BaseStation(0, rec.channel, 0, np.eye(4), np.zeros((2, 7)), 2, {"unsynced": rec.describe()})


def measurements_from_bare_pulses(light: np.ndarray, obj, cfg=None, probes: int = 6):
    """(t, lh, sensor, axis, angle) arrays, the station and the recovery, from bare pulses, or None.

    `light` (n,4): host time s, raw sensor id, length ticks, start tick (32-bit) per pulse (a USB
    stream's `light_lh1` rows). A crossing's time is the pulse's centre. The plane order is the one
    under which more of `probes` cycles spread over the recording fit (seeded, each on its own; the
    lower median residual on a tie).
    """
    from .imu import device_to_host_time
    light = np.asarray(light, float).reshape(-1, 4)
    if len(light) == 0:
        return None
    tick = unwrap_ticks(light[:, 3].astype(np.int64)) + 0.5 * light[:, 2]
    sensor = obj.map_raw_sensors(light[:, 1].astype(int))
    ok = sensor >= 0
    order = np.flatnonzero(ok)[np.argsort(tick[ok], kind="stable")]
    tick, sensor, t_host = tick[order], sensor[order], light[order, 0]
    rec = recover_sweeps(tick, sensor)
    if rec is None:
        return None
    t = device_to_host_time(np.floor(tick).astype(np.int64), t_host)
    station = station_for(rec)
    best = None
    for flipped in (False, True):
        plane, ang = sweep_angles(tick, rec, flipped)
        # a crossing within 30 deg of the turn's start is no sweep of this station (another station's,
        # a reflection): the planes reach there only beyond the station's field of view
        k = np.abs(ang + np.where(plane == 1, np.pi / 3, -np.pi / 3)) < 5 * np.pi / 6
        meas = (t[k], np.zeros(int(k.sum()), int), sensor[k], plane[k], ang[k])
        score = _probe(obj, station, meas, cfg, probes)
        if best is None or score > best[0]:
            best = (score, meas)
    return best[1], station, rec


def _probe(obj, station: BaseStation, meas, cfg, n: int) -> tuple[int, float]:
    """(cycles that fit, -median rms) of `n` cycles spread over `meas`, each seeded on its own."""
    from .solver import OK, CycleProblem, SolverConfig, cycle_bounds, fit_cycle
    cfg = cfg or SolverConfig()
    t = meas[0]
    starts = cycle_bounds(t, cfg.cycle_s)
    ends = np.r_[starts[1:], len(t)]
    fits, rms = 0, []
    for c in np.unique(np.linspace(0, len(starts) - 1, n).astype(int)) if len(starts) else []:
        a, b = starts[c], ends[c]
        prob = CycleProblem(obj, [station], *(x[a:b] for x in meas[1:]))
        if len(np.unique(prob.sensor)) < cfg.min_sensors:
            continue
        f = fit_cycle(prob, [station], cfg)
        if f.status == OK:
            fits += 1
            rms.append(float(np.sqrt(np.mean(f.res ** 2))))
    return fits, -float(np.median(rms)) if rms else -np.inf
