"""Lighthouse 2.0 sweep model: angles of points seen by a base station, and time -> angle.

Model per libsurvive's survive_reproject_gen2.c (facts only): two rotor planes tilted +/-30 deg
(plus the per-axis `tilt`), with `curve`, `ogee` (sinusoidal curve modulation), `gibbous` and
`phase` terms. Point coordinates are in the station frame (station looks along -z).
"""
from __future__ import annotations

import numpy as np

# channel (mode) -> rotor frequency in Hz
CHANNEL_HZ = np.array([50.0521, 50.1567, 50.3673, 50.5796, 50.6864, 50.9014, 51.0096, 51.1182,
                       51.2273, 51.6685, 52.2307, 52.6894, 52.9217, 53.2741, 53.7514, 54.1150])
TICK_HZ = 48e6
# polynomial correcting the curve term for the elevation (libsurvive's calibration series)
_SERIES = (-8.0108022e-06, 0.0028679863, 5.3685255000000001e-06, 0.0076069798000000001, 0.0, 0.0)


def _series(s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    # Horner recurrences a_i = a_(i-1) s + m_(i-1), m_i = m_(i-1) s + f_i (f_4 = f_5 = 0),
    # unrolled: m = f0 s^5 + f1 s^4 + f2 s^3 + f3 s^2, a = its derivative-like companion
    f0, f1, f2, f3 = _SERIES[:4]
    s2 = s * s
    m = s2 * (f3 + s * (f2 + s * (f1 + s * f0)))
    a = s * (2 * f3 + s * (3 * f2 + s * (4 * f1 + s * 5 * f0)))
    return m, a


def reproject_axis(p_lh: np.ndarray, cal_rows: np.ndarray, axis: np.ndarray | int) -> np.ndarray:
    """Sweep angle (rad) of points `p_lh` (n,3) on `axis` (n,) or scalar 0/1.

    `cal_rows` (n,7) or (7,): the calibration row of that axis for each point (CAL_FIELDS order).
    """
    p_lh = np.asarray(p_lh, float)
    axis = np.asarray(axis)
    c = np.asarray(cal_rows, float)
    if c.ndim == 1:
        c = np.broadcast_to(c, (len(p_lh), 7))
    phase, tilt, curve, gibpha, gibmag, ogeephase, ogeemag = c.T
    X, Y, Z = p_lh[:, 0], p_lh[:, 1], -p_lh[:, 2]
    B = np.arctan2(Z, X)
    ydeg = tilt + (1.0 - 2.0 * (axis == 1)) * (np.pi / 6.0)
    tan_a = np.tan(ydeg)
    norm_xz = np.hypot(X, Z)
    asin_arg = np.clip(tan_a * Y / norm_xz, -1, 1)
    sin_y, cos_y = np.sin(ydeg), np.cos(ydeg)
    sin_part = np.sin(B - np.arcsin(asin_arg) + ogeephase) * ogeemag
    norm_xyz = np.sqrt(X * X + Y * Y + Z * Z)
    asin_out = np.arcsin(np.clip(Y / norm_xyz / cos_y, -1, 1))
    mod, acc = _series(asin_out)
    curved = sin_part + curve
    asin_arg2 = np.clip(asin_arg + mod * curved / (cos_y - acc * curved * sin_y), -1, 1)
    asin_out2 = np.arcsin(asin_arg2)
    return B - asin_out2 + np.sin(B - asin_out2 + gibpha) * gibmag - phase - np.pi / 2.0


def reproject(p_lh: np.ndarray, cal: np.ndarray) -> np.ndarray:
    """Both axis angles (n,2) of points (n,3); cal (2,7)."""
    return np.stack([reproject_axis(p_lh, cal[0], 0), reproject_axis(p_lh, cal[1], 1)], axis=1)


def sweep_phase(dt_ticks: np.ndarray, channel: np.ndarray | int) -> np.ndarray:
    """Rotor phase 2*pi*(dt mod T)/T of a hit `dt_ticks` (48 MHz) after its channel's sync."""
    period = TICK_HZ / CHANNEL_HZ[np.asarray(channel)]
    return 2.0 * np.pi * np.mod(np.asarray(dt_ticks, float), period) / period


def sweep_angle(dt_ticks: np.ndarray, channel: np.ndarray | int) -> tuple[np.ndarray, np.ndarray]:
    """(plane (n,) int, angle (n,) rad) of sweep hits, in the convention of reproject_axis.

    The first plane sweeps the first half turn after the sync, the second the other half; their
    angles are the phase less 2*pi/3 and 4*pi/3 (checked against libsurvive's `B` lines).
    """
    ph = sweep_phase(dt_ticks, channel)
    plane = (ph >= np.pi).astype(int)
    return plane, ph - np.where(plane == 1, 4.0 * np.pi / 3.0, 2.0 * np.pi / 3.0)


def _dasin(u: np.ndarray) -> np.ndarray:
    """d asin(u) / du, 0 where the argument was clipped (the model is flat there)."""
    inside = np.abs(u) < 1.0
    return np.where(inside, 1.0 / np.sqrt(np.where(inside, 1.0 - u * u, 1.0)), 0.0)


def axis_constants(cal_rows: np.ndarray, axis: np.ndarray) -> tuple:
    """The terms of `reproject_axis_grad` that depend on the measurement, not on the point: (phase,
    curve, gibpha, gibmag, ogeephase, ogeemag, tan, sin, cos of the plane's tilt), each (n,) and
    contiguous. `cal_rows` (n,7), `axis` (n,). A solver evaluates the same measurements at every
    iteration and keeps these."""
    c = np.asarray(cal_rows, float)
    phase, tilt, curve, gibpha, gibmag, ogeephase, ogeemag = (np.ascontiguousarray(x) for x in c.T)
    ydeg = tilt + (1.0 - 2.0 * (np.asarray(axis) == 1)) * (np.pi / 6.0)
    return phase, curve, gibpha, gibmag, ogeephase, ogeemag, np.tan(ydeg), np.sin(ydeg), np.cos(ydeg)


def reproject_axis_grad(p_lh: np.ndarray, cal_rows: np.ndarray, axis: np.ndarray,
                        consts: tuple | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(angle (n,), d angle / d p_lh (n,3)): `reproject_axis` and its analytic gradient.

    The chain rule through every term of the model (the solver's Jacobian); checked against finite
    differences in the tests. Gradients are carried as (3, n) arrays of (d/dX, d/dY, d/dZ), one numpy
    call for the three components: the solver calls this a few times per cycle on a few dozen
    points, so the number of calls, not their size, is its cost. `consts`: `axis_constants` of
    `cal_rows` and `axis`, if kept (then those two are not read).
    """
    p_lh = np.asarray(p_lh, float)
    if consts is None:
        c = np.asarray(cal_rows, float)
        consts = axis_constants(np.broadcast_to(c, (len(p_lh), 7)) if c.ndim == 1 else c,
                                np.broadcast_to(axis, (len(p_lh),)))
    phase, curve, gibpha, gibmag, ogeephase, ogeemag, tan_a, sin_y, cos_y = consts
    X, Y, Z = p_lh[:, 0], p_lh[:, 1], -p_lh[:, 2]
    xz2 = X * X + Z * Z
    B = np.arctan2(Z, X)
    zero = np.zeros_like(X)
    dB = np.array([-Z / xz2, zero, X / xz2])
    nxz = np.sqrt(xz2)
    u_raw = tan_a * Y / nxz
    u = np.minimum(np.maximum(u_raw, -1.0), 1.0)
    f = tan_a / nxz * (np.abs(u_raw) < 1)
    du = np.array([-f * Y * X / xz2, f, -f * Y * Z / xz2])
    asin_u = np.arcsin(u)
    arg = B - asin_u + ogeephase
    sin_part = np.sin(arg) * ogeemag
    dsin_part = (np.cos(arg) * ogeemag) * (dB - _dasin(u_raw) * du)
    n2 = X * X + Y * Y + Z * Z
    nxyz = np.sqrt(n2)
    v_raw = Y / nxyz / cos_y
    v = np.minimum(np.maximum(v_raw, -1.0), 1.0)
    k = _dasin(v_raw) / (nxyz * cos_y)
    ky = k * Y / n2
    ds = np.array([-ky * X, k - ky * Y, -ky * Z])
    f0, f1, f2, f3 = _SERIES[:4]
    s = np.arcsin(v)
    mod, acc = _series(s)
    dmod_ds = s * (2 * f3 + s * (3 * f2 + s * (4 * f1 + s * 5 * f0)))
    dacc_ds = 2 * f3 + s * (6 * f2 + s * (12 * f1 + s * 20 * f0))
    curved = sin_part + curve
    N = mod * curved
    D = cos_y - acc * curved * sin_y
    w_raw = u + N / D
    w = np.minimum(np.maximum(w_raw, -1.0), 1.0)
    asin_out2 = np.arcsin(w)
    arg2 = B - asin_out2 + gibpha
    out = B - asin_out2 + np.sin(arg2) * gibmag - phase - np.pi / 2.0
    # d(N/D) = (dN D - N dD) / D^2, dN = mod' ds curved + mod dsin, dD = -sin_y (acc' ds curved + acc dsin)
    D2 = D * D
    a_s = (dmod_ds * curved * D + N * sin_y * dacc_ds * curved) / D2
    a_p = (mod * D + N * sin_y * acc) / D2
    g = (dB - _dasin(w_raw) * (du + a_s * ds + a_p * dsin_part)) * (1.0 + np.cos(arg2) * gibmag)
    g[2] = -g[2]
    return out, g.T
