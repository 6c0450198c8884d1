"""Synthetic data with known truth for the calibration and tracker-check tests (issue 7)."""
from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from scanmap import geometry as g
from pipelines.calibration.handeye import Samples
from pipelines.calibration.stations import generate_stations


def random_T(rng, t_scale, angle_deg=180.0):
    rv = Rotation.random(random_state=rng.integers(1 << 31)).as_rotvec()
    rv = rv / max(np.linalg.norm(rv), 1e-12) * math.radians(rng.uniform(0, angle_deg))
    return g.make_T(Rotation.from_rotvec(rv).as_matrix(), rng.normal(0, t_scale, 3))


def handeye_truth(seed):
    """X = T_tool_tracker (a tracker ~8 cm off the flange), Y = T_base_vr (tracking frame ~2 m away)."""
    rng = np.random.default_rng(seed)
    X = random_T(rng, 0.05)
    X[:3, 3] += [0.0, 0.0, 0.06]
    Y = random_T(rng, 1.0)
    Y[:3, 3] += [1.5, 0.5, 1.0]
    return X, Y


def handeye_samples(seed, n_stations=20, readings=10, sigma_mm=0.3, sigma_deg=0.05, outlier_station=None,
                    outlier_mm=15.0, outlier_mode="station"):
    """Readings at stations from generate_stations; tracker noise per reading sigma_mm per axis and a
    random rotation of sigma_deg per axis. outlier_station gets a shift of outlier_mm on every reading
    ("station": a jump before the reading) or on its last 40 % ("during")."""
    X, Y = handeye_truth(seed)
    rng = np.random.default_rng(seed + 1000)
    A = generate_stations(n_stations, seed=seed)
    B = g.invert(Y)[None] @ A @ X[None]
    ids, TA, TB = [], [], []
    for i in range(n_stations):
        for k in range(readings):
            Bn = B[i].copy()
            Bn[:3, :3] = Rotation.from_rotvec(rng.normal(0, math.radians(sigma_deg), 3)).as_matrix() @ Bn[:3, :3]
            Bn[:3, 3] += rng.normal(0, sigma_mm * 1e-3, 3)
            if i == outlier_station and (outlier_mode == "station" or k >= 0.6 * readings):
                d = rng.normal(size=3)
                Bn[:3, 3] += outlier_mm * 1e-3 * d / np.linalg.norm(d) if outlier_mode == "during" else 0
                if outlier_mode == "station":
                    Bn[:3, 3] += outlier_mm * 1e-3 * np.array([0.6, -0.48, 0.64])
            ids.append(str(i))
            TA.append(A[i])
            TB.append(Bn)
    return Samples(ids, np.array(TA), np.array(TB)), X, Y


def tracker_stream(seed, duration_s=60.0, rate_hz=100.0, jitter_mm=0.3, drift_mm=1.5, drift_tau_s=15.0,
                   motion="static", n_steps=0, n_spikes=0, n_frozen=0, step_range_mm=(5.0, 30.0),
                   spike_mm=(5.0, 20.0), stroke_m=0.5, speed=0.1, accel=0.5, rot_jitter_deg=0.02):
    """Simulated Lighthouse pose stream with known faults.

    jitter: 3D RMS jitter_mm, split into white noise and a coloured (AR(1), 0.2 s) part of half its size; drift: an
    exponential settling of drift_mm over drift_tau_s plus a slow linear creep; steps: persistent jumps
    (random direction, size in step_range_mm) at least 2 s apart; spikes: 1-3 sample excursions; frozen:
    0.2-2 s stretches repeating the last pose exactly. motion "linear": back-and-forth trapezoidal
    profile along a random direction over stroke_m. Returns (t, T (n,4,4), valid, truth dict)."""
    rng = np.random.default_rng(seed)
    n = int(duration_s * rate_hz)
    t = 1.7e9 + np.arange(n) / rate_hz + rng.normal(0, 0.02 / rate_hz, n)
    tt = t - t[0]
    base = np.array([0.8, -0.3, 1.2])
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    if motion == "linear":
        # back and forth: accelerate, cruise, decelerate, pause 1 s, repeat
        ta = speed / accel
        tc = (stroke_m - speed * ta) / speed
        seg = 2 * ta + tc
        period = 2 * (seg + 1.0)

        def s_of(u):
            u = np.clip(u, 0, seg)
            return np.where(u < ta, 0.5 * accel * u ** 2,
                            np.where(u < ta + tc, 0.5 * accel * ta ** 2 + speed * (u - ta),
                                     stroke_m - 0.5 * accel * (seg - u) ** 2))
        ph = tt % period
        s = np.where(ph < seg + 1.0, s_of(ph), stroke_m - s_of(ph - seg - 1.0))
        p_true = base + s[:, None] * direction
    else:
        p_true = np.broadcast_to(base, (n, 3)).copy()
    drift = (drift_mm * 1e-3 * (1 - np.exp(-tt / drift_tau_s)))[:, None] * np.array([0.6, 0.3, -0.74]) \
        + (0.2e-3 * tt / 60.0)[:, None] * np.array([0.0, 0.7, 0.7])
    ar = np.zeros((n, 3))
    sig_axis = jitter_mm * 1e-3 / math.sqrt(3) / math.sqrt(0.9 ** 2 + 0.45 ** 2)
    e = rng.normal(0, 0.45 * sig_axis * math.sqrt(1 - 0.95 ** 2), (n, 3))
    for i in range(1, n):
        ar[i] = 0.95 * ar[i - 1] + e[i]
    p = p_true + drift + ar + rng.normal(0, 0.9 * sig_axis, (n, 3))
    truth = {"steps": [], "spikes": [], "frozen": []}
    margin = int(1.5 * rate_hz)
    used = []

    def pick(span):
        for _ in range(1000):
            i = int(rng.integers(margin, n - margin - span))
            if all(abs(i - u) > 2 * rate_hz for u in used):
                used.append(i)
                return i
        raise RuntimeError("no room for another fault")
    for _ in range(n_steps):
        i = pick(0)
        d = rng.normal(size=3)
        size = rng.uniform(*step_range_mm)
        p[i:] += size * 1e-3 * d / np.linalg.norm(d)
        truth["steps"].append((float(t[i]), size))
    for _ in range(n_spikes):
        L = int(rng.integers(1, 4))
        i = pick(L)
        d = rng.normal(size=3)
        size = rng.uniform(*spike_mm)
        p[i:i + L] += size * 1e-3 * d / np.linalg.norm(d)
        truth["spikes"].append((float(t[i]), size))
    R0 = Rotation.from_euler("xyz", [10, -20, 30], degrees=True)
    R = (Rotation.from_rotvec(rng.normal(0, math.radians(rot_jitter_deg), (n, 3))) * R0).as_matrix()
    T = g.make_T(R, p)
    for _ in range(n_frozen):
        L = int(rng.uniform(0.2, 2.0) * rate_hz)
        i = pick(L)
        T[i + 1:i + L] = T[i]
        truth["frozen"].append((float(t[i]), float(t[i + L])))
    return t, T, np.ones(n, bool), truth
