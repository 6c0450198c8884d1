"""Tracker diagnostics on a recorded pose stream: drift, settling, noise, jumps, frozen stretches, and
for a linear motion the straightness (cylinder radius) and travelled distance; a verdict for scanning.

Jumps are found as steps between two short local polynomial fits (before / after each sample boundary,
order 0 for a static stream, order 2 for a moving one), thresholded at the larger of a floor and a
multiple of the stream's own noise, so tracker jitter (0.1-1 mm) and slow drift do not raise alarms.
Single-sample outliers ("spikes") are found against a running median. Holds, losses and the event
type are those of scanmap.faults: a held position is a hold even while the gyro keeps the orientation
moving (a live tracker never repeats its position exactly).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from scipy.ndimage import median_filter, uniform_filter1d
from scipy.signal import savgol_filter
from scipy.spatial.transform import Rotation

from scanmap.errors import ScanmapError
from scanmap.faults import FaultEvent, find_holds, find_losses, runs


Event = FaultEvent   # the one event type of scanmap.faults (kinds "step" | "spike" | "frozen" | "hold" | "loss" | "gap")


@dataclass
class TrackerReport:
    motion: str
    n_samples: int
    duration_s: float
    rate_hz: float
    stats: dict
    jumps: list[Event]
    frozen: list[Event]
    lost: list[Event]
    gaps: list[Event]
    fit_for_scan: bool
    reasons: list[str]
    warnings: list[str]
    detection_limit_mm: float
    series: dict = field(default_factory=dict, repr=False)   # arrays for the plots; not in the JSON

    def to_dict(self) -> dict:
        ev = lambda lst: [asdict(e) for e in lst]
        return {"motion": self.motion, "n_samples": self.n_samples, "duration_s": self.duration_s,
                "rate_hz": self.rate_hz, "fit_for_scan": self.fit_for_scan, "reasons": self.reasons,
                "warnings": self.warnings, "jump_detection_limit_mm": self.detection_limit_mm,
                "step_threshold_mm": self.stats.get("step_threshold_mm"),
                "spike_threshold_mm": self.stats.get("spike_threshold_mm"),
                "stats": self.stats, "jumps": ev(self.jumps), "frozen": ev(self.frozen),
                "lost": ev(self.lost), "gaps": ev(self.gaps)}


def _runs(mask: np.ndarray):
    """(start, end_inclusive) of each run of True (scanmap.faults.runs, end made inclusive)."""
    return [(a, b - 1) for a, b in runs(mask)]


def find_frozen(t, T, min_samples=3, tol=1e-9, valid=None):
    """Holds of >= min_samples valid samples whose position repeats (scanmap.faults.find_holds: kind
    "frozen" when the orientation repeats too, "hold" when the gyro keeps it moving; a hold while
    flagged invalid is a loss). Returns (events, repeat_mask (n,) True on the held samples)."""
    valid = np.ones(len(t), bool) if valid is None else valid
    events = find_holds(t, T, valid, min_s=0.0, min_samples=min_samples, rot_tol=tol, dead_reckoning=False)
    rep = np.zeros(len(t), bool)
    for e in events:
        rep[e.i_start + 1:e.i_end + 1] = True
    return events, rep


def _endpoint_weights(k: int, order: int, before: bool) -> np.ndarray:
    """FIR weights giving a polynomial fit's value at the boundary between two sample windows of k."""
    tau = np.arange(-k, 0, dtype=float) if before else np.arange(0, k, dtype=float)
    V = np.vander(tau / k, order + 1, increasing=True)
    e = np.vander(np.array([-0.5 / k]), order + 1, increasing=True)[0]
    return e @ np.linalg.pinv(V)


def step_statistic(y: np.ndarray, k: int, order: int) -> np.ndarray:
    """y (n,d) -> (n,d) difference between the after- and before-window fits at each boundary i
    (between samples i-1 and i); zero where a full window does not fit."""
    n = len(y)
    out = np.zeros_like(y)
    if n < 2 * k + 1:
        return out
    W = sliding_window_view(y, k, axis=0)          # (n-k+1, d, k)
    B = W @ _endpoint_weights(k, order, True)      # B[j] = before-estimate for boundary j+k
    A = W @ _endpoint_weights(k, order, False)     # A[j] = after-estimate for boundary j
    out[k:n - k + 1] = A[k:n - k + 1] - B[0:n - 2 * k + 1]
    return out


def _mad_sigma(x: np.ndarray) -> float:
    x = x[np.isfinite(x)]
    if len(x) == 0:
        return 0.0
    return float(1.4826 * np.median(np.abs(x - np.median(x))))


def find_steps(y, k, order, floor, n_sigma, breaks=()):
    """Steps in y (n,d) (units of floor), greedily: take the largest, remove it from the series, repeat, so
    the side lobes a step leaves in neighbouring windows are not reported as steps of their own.

    breaks: indices where the series is cut (time gaps in a moving stream): no step is looked for across
    them. Returns (list of (i, step_vec), threshold, per-axis sigma, corrected y)."""
    y = np.array(y, float)
    n = len(y)
    cuts = [0] + sorted(int(b) for b in breaks if 0 < b < n) + [n]
    segs = [(a, b) for a, b in zip(cuts[:-1], cuts[1:]) if b - a >= 2 * k + 1]

    def stat():
        s = np.zeros_like(y)
        ok = np.zeros(n, bool)
        for a, b in segs:
            s[a:b] = step_statistic(y[a:b], k, order)
            ok[a + k:b - k + 1] = True
        return s, ok
    s, ok = stat()
    sig = max((_mad_sigma(s[ok, j]) for j in range(y.shape[1])), default=0.0)
    thr = max(floor, n_sigma * sig)
    out = []
    for _ in range(200):
        mag = np.where(ok, np.linalg.norm(s, axis=1), 0.0)
        i = int(np.argmax(mag))
        if mag[i] <= thr:
            break
        out.append((i, s[i].copy()))
        y[i:] -= s[i]
        s, ok = stat()
    out.sort(key=lambda e: e[0])
    return out, thr, sig, y


def find_spikes(y, half_width, floor, n_sigma, trend_window=0):
    """Samples far from the running median (outliers of up to half_width samples). Returns (runs, thr, med).

    trend_window > 0 (a moving tracker): the median is taken about a local quadratic trend (of the
    median-filtered series), since a short excursion moves the plain median of a ramp by its own length."""
    size = (2 * half_width + 1, 1)
    trend = 0.0
    if trend_window > 0 and len(y) > trend_window:
        trend = savgol_filter(median_filter(y, size=size, mode="nearest"), trend_window | 1, 2, axis=0, mode="interp")
    med = median_filter(y - trend, size=size, mode="nearest") + trend
    r = y - med
    sig = max(_mad_sigma(r[:, j]) for j in range(y.shape[1]))
    thr = max(floor, n_sigma * sig)
    mag = np.linalg.norm(r, axis=1)
    return [(a, b, float(mag[a:b + 1].max())) for a, b in _runs(mag > thr)], thr, med


def _occupied_blocks(t, block_s, nb):
    """Block number of each sample, renumbered over the occupied blocks only: (n,) int in [0, n). A time
    gap of 1e9 s would otherwise ask bincount for 5e8 empty blocks (tens of GB)."""
    b = np.minimum((t - t[0]) // block_s, nb - 1)
    return np.unique(b, return_inverse=True)[1].reshape(-1)


def _block_sigma(t, p_mm, block_s):
    """Per-axis noise (mm) of block_s means, from differences of neighbouring blocks (drift cancels)."""
    nb = int((t[-1] - t[0]) // block_s)
    if nb < 6:
        return 0.0
    b = _occupied_blocks(t, block_s, nb)
    cnt = np.bincount(b)
    pb = np.stack([np.bincount(b, p_mm[:, j]) for j in range(3)], axis=1)[cnt > 0] / cnt[cnt > 0, None]
    return max(_mad_sigma(np.diff(pb[:, j])) for j in range(3)) / np.sqrt(2)


def _drift_rate(t, p_mm, block_s=2.0):
    """Drift speed (mm/min) of p_mm (n,3) over t (n,) and its standard error, from a line fitted to block
    means (blocks of block_s, longer than the jitter's correlation)."""
    nb = int((t[-1] - t[0]) // block_s)
    if nb < 4:
        return 0.0, float("inf")
    b = _occupied_blocks(t, block_s, nb)
    cnt = np.bincount(b)
    ok = cnt > 0
    nb = int(ok.sum())
    if nb < 4:
        return 0.0, float("inf")
    tb = np.bincount(b, t - t[0], len(cnt))[ok] / cnt[ok]
    pb = np.stack([np.bincount(b, p_mm[:, j], len(cnt)) for j in range(3)], axis=1)[ok] / cnt[ok, None]
    A = np.stack([tb, np.ones(nb)], axis=1)
    coef, *_ = np.linalg.lstsq(A, pb, rcond=None)
    res = pb - A @ coef
    s2 = (res ** 2).sum(axis=0) / max(nb - 2, 1)
    se_axis = np.sqrt(s2 / ((tb - tb.mean()) ** 2).sum())
    v = coef[0]
    speed = float(np.linalg.norm(v))
    se = float(np.sqrt(np.sum((v / max(speed, 1e-12)) ** 2 * se_axis ** 2))) if speed > 0 else float(se_axis.max())
    return 60.0 * speed, 60.0 * se


def _prepare(t, T, valid):
    """Arrays sorted by time, invalid where not finite; (t, T, valid, dt, dt_med)."""
    t = np.asarray(t, float)
    T = np.asarray(T, float)
    n = len(t)
    if n < 20:
        raise ScanmapError(f"tracker-check: only {n} poses; need at least 20")
    valid = np.asarray(valid, bool) & np.all(np.isfinite(T.reshape(len(T), -1)), axis=1)
    if np.any(np.diff(t) <= 0):
        order_ = np.argsort(t, kind="stable")
        t, T, valid = t[order_], T[order_], valid[order_]
    dt = np.diff(t)
    dt_med = float(np.median(dt[dt > 0])) if np.any(dt > 0) else 0.0
    if dt_med <= 0:
        raise ScanmapError("tracker-check: timestamps do not advance")
    return t, T, valid, dt, dt_med


def _stream_events(t, T, valid, dt, dt_med, cfg):
    """Losses, gaps, holds (scanmap.faults) and the live valid samples (idx) the rest is measured on."""
    lost = find_losses(t, valid, inner_only=False)
    gaps = [Event("gap", float(t[i]), float(t[i + 1]), int(i), int(i + 1), note=f"{dt[i]:.3f} s without a sample")
            for i in np.flatnonzero(dt > cfg.gap_factor * dt_med)]
    frozen, rep = find_frozen(t, T, cfg.frozen_min_samples, valid=valid)
    frozen = [e for e in frozen if e.t_end - e.t_start >= cfg.frozen_min_s]
    use = valid & ~rep
    idx = np.flatnonzero(use)
    if len(idx) < 20:
        raise ScanmapError(f"tracker-check: only {len(idx)} live valid poses out of {len(t)}")
    return lost, gaps, frozen, idx


def _jumps(t, T, idx, rate, dt_med, motion, cfg, gaps, frozen, lost):
    """Spikes and steps of the live samples idx: (jumps, detection_limit_mm, clean (k, 3) mm with the
    jumps taken out, rv_deg (k, 3) rotation vectors, steps, spikes, (step, spike) thresholds)."""
    tu = t[idx]
    p = T[idx, :3, 3]
    R = T[idx, :3, :3]
    R_ref = Rotation.from_matrix(R).mean()
    rv_deg = np.degrees((R_ref.inv() * Rotation.from_matrix(R)).as_rotvec())

    # jumps: spikes against a running median, then steps on the cleaned series
    spikes, spike_thr, med = find_spikes(1e3 * p, cfg.spike_half_width, cfg.spike_mm, cfg.n_sigma)
    clean = 1e3 * p.copy()
    for a, b, _ in spikes:
        clean[a:b + 1] = med[a:b + 1]
    order = 0 if motion == "static" else 2
    win = cfg.step_window_s if motion == "static" else cfg.step_window_linear_s
    k = max(5, int(round(win * rate)))
    if motion == "static":
        breaks = np.zeros(0, int)
    else:
        # a moving tracker goes on moving while frozen or lost: no model bridges the gap
        breaks = np.flatnonzero(np.diff(tu) > cfg.gap_factor * dt_med) + 1
    steps, step_thr, step_sig, clean = find_steps(clean, k, order, cfg.jump_mm, cfg.n_sigma, breaks)
    rsteps, rot_thr, _, rv_deg = find_steps(rv_deg, k, order, cfg.jump_deg, cfg.n_sigma, breaks)
    if motion == "linear":
        # short excursions on a ramp shift its running median by their own length: look again about a
        # local quadratic trend, now that the steps are out, segment by segment
        cuts = [0, *breaks.tolist(), len(clean)]
        seen = {a for a, _, _ in spikes}
        for a0, b0 in zip(cuts[:-1], cuts[1:]):
            if b0 - a0 <= 2 * k:
                continue
            sp2, thr2, med2 = find_spikes(clean[a0:b0], cfg.spike_half_width, cfg.spike_mm, cfg.n_sigma, k)
            spike_thr = max(spike_thr, thr2)
            for a, b, m in sp2:
                if not any(abs(a0 + a - x) <= cfg.spike_half_width for x in seen):
                    spikes.append((a0 + a, a0 + b, m))
                    clean[a0 + a:a0 + b + 1] = med2[a:b + 1]
        spikes.sort()
    jumps = []
    gap_bounds = set()
    for e in gaps + frozen + lost:
        gap_bounds.add(e.i_end + 1 if e.kind != "gap" else e.i_end)
    for a, b, m in spikes:
        jumps.append(Event("spike", float(tu[a]), float(tu[b]), int(idx[a]), int(idx[b]), size_mm=m,
                           note=f"{b - a + 1} sample(s) off the running median"))
    step_is = {i for i, _ in steps}
    for i, v in steps:
        # is there a rotation step at the same boundary?
        ang = max((float(np.linalg.norm(rv)) for j, rv in rsteps if abs(j - i) <= k // 2), default=0.0)
        note = "after an occlusion/gap" if any(abs(idx[i] - gb) <= 1 for gb in gap_bounds) else ""
        jumps.append(Event("step", float(tu[i]), float(tu[i]), int(idx[i]), int(idx[i]),
                           size_mm=float(np.linalg.norm(v)), angle_deg=ang, note=note))
    for j, rv in rsteps:
        if not any(abs(j - i) <= k // 2 for i in step_is):
            jumps.append(Event("step", float(tu[j]), float(tu[j]), int(idx[j]), int(idx[j]), size_mm=0.0,
                               angle_deg=float(np.linalg.norm(rv)), note="rotation only"))
    jumps.sort(key=lambda e: e.t_start)
    detection_limit = float(max(step_thr, spike_thr))

    return jumps, detection_limit, clean, rv_deg, steps, spikes, (step_thr, spike_thr)


def _noise_stats(tu, clean, rv_deg, rate, motion, cfg, idx, steps, spikes, frozen, lost, thresholds):
    """Trend and high-pass noise of the cleaned series: (stats, trend, hp)."""
    # smooth trend (drift) and high-pass noise, on the series with the detected jumps taken out
    step_thr, spike_thr = thresholds
    ks = max(3, int(round(cfg.smooth_s * rate)))
    if motion == "static":
        trend = uniform_filter1d(clean, ks, axis=0, mode="nearest")
    else:
        # a local quadratic follows the robot's accelerations; a running mean would call them noise
        kq = max(5, int(round(cfg.step_window_linear_s * rate)) | 1)
        kq = min(kq, len(clean) - 1 + len(clean) % 2)     # savgol's window must fit the series (odd)
        trend = savgol_filter(clean, kq, 2, axis=0, mode="interp")
    hp = clean - trend
    stats = {"rate_hz": rate, "samples_used": int(len(idx)), "jumps_removed_before_stats": len(steps) + len(spikes),
             "noise_std_mm": np.std(hp, axis=0).tolist(),
             "noise_rms_mm": float(np.sqrt(np.mean(np.sum(hp ** 2, axis=1)))),
             "rotation_noise_std_deg": np.std(rv_deg - uniform_filter1d(rv_deg, ks, axis=0, mode="nearest"),
                                              axis=0).tolist(),
             "step_threshold_mm": float(step_thr), "spike_threshold_mm": float(spike_thr),
             "frozen_total_s": float(sum(e.t_end - e.t_start for e in frozen)),
             "lost_total_s": float(sum(e.t_end - e.t_start for e in lost))}
    return stats, trend, hp


def _static_verdict(tu, clean, trend, stats, series, reasons, warnings, ks, cfg):
    """Drift, settling and absolute error of a tracker at rest (fills stats, series, reasons, warnings)."""
    mean = clean.mean(axis=0)
    err = np.linalg.norm(clean - mean, axis=1)
    dur = tu[-1] - tu[0]
    tail = tu - tu[0] >= dur * (1 - cfg.final_fraction)
    # drift rate over a long final window; its standard error from 2 s block means, because over
    # seconds the coloured part of the jitter looks like drift
    rate_tail = tu - tu[0] >= dur - min(max(cfg.final_fraction * dur, cfg.drift_rate_window_s), dur / 2)
    final = clean[tail].mean(axis=0)
    dev = np.linalg.norm(trend - final, axis=1)
    # the 1 s trend still carries jitter: a noisy tracker settles "within" what its own trend wanders
    settle_thr = max(cfg.settle_mm, 3.5 * np.sqrt(3) * _block_sigma(tu, clean, cfg.smooth_s))
    outside = np.flatnonzero(dev > settle_thr)
    if len(outside) == 0:
        settle_t = 0.0
    elif outside[-1] >= len(dev) - 1 - ks:
        settle_t = None
    else:
        settle_t = float(tu[outside[-1] + 1] - tu[0])
    if settle_t is not None and settle_t > dur * (1 - cfg.final_fraction):
        # "settled" only in the final window that defines the final position proves nothing
        settle_t = None
    drift_rate, drift_rate_se = _drift_rate(tu[rate_tail], clean[rate_tail])
    if drift_rate - 2 * drift_rate_se > cfg.max_drift_rate_mm_per_min:
        reasons.append(f"still drifting {drift_rate:.2f} +- {drift_rate_se:.2f} mm/min at the end "
                       f"(limit {cfg.max_drift_rate_mm_per_min})")
    elif drift_rate_se > cfg.max_drift_rate_mm_per_min:
        warnings.append(f"drift rate {drift_rate:.2f} +- {drift_rate_se:.2f} mm/min: too uncertain to judge; "
                        "record longer")
    stats.update({
        "std_about_mean_mm": np.std(clean, axis=0).tolist(),
        "abs_error_mm": {"mean": float(err.mean()), "rms": float(np.sqrt(np.mean(err ** 2))),
                         "p95": float(np.percentile(err, 95)), "max": float(err.max())},
        "drift_mm": float(dev.max()), "settle_threshold_mm": settle_thr, "settling_time_s": settle_t,
        "final_drift_rate_mm_per_min": drift_rate, "final_drift_rate_se_mm_per_min": drift_rate_se,
        "mean_position_m": (mean / 1e3).tolist()})
    series.update({"err_mm": err, "dev_mm": dev, "mean_mm": mean})
    if settle_t is None:
        reasons.append(f"position has not settled within {settle_thr:.2f} mm by the end "
                       f"(drift {dev.max():.2f} mm); let the tracker warm up and record again")


def _linear_verdict(clean, stats, series, reasons, ks, nominal_length_m, cfg):
    """Straightness and travelled distance of a linear motion (fills stats, series, reasons)."""
    c = clean.mean(axis=0)
    _, _, Vt = np.linalg.svd(clean - c, full_matrices=False)
    d = Vt[0]
    s_along = (clean - c) @ d
    perp = (clean - c) - np.outer(s_along, d)
    r = np.linalg.norm(perp, axis=1)
    s_tr = uniform_filter1d(s_along, ks, mode="nearest")
    stroke = float(np.percentile(s_tr, 99.9) - np.percentile(s_tr, 0.1))
    path = float(np.abs(np.diff(s_tr)).sum())
    stats.update({"direction": d.tolist(), "cylinder_radius_mm": float(r.max()),
                  "cylinder_radius_p99_mm": float(np.percentile(r, 99)),
                  "line_rms_mm": float(np.sqrt(np.mean(r ** 2))),
                  "stroke_mm": stroke, "path_length_mm": path})
    if nominal_length_m is not None:
        stats["nominal_length_mm"] = 1e3 * nominal_length_m
        stats["length_error_mm"] = stroke - 1e3 * nominal_length_m
        if abs(stroke - 1e3 * nominal_length_m) > cfg.length_tol_mm:
            reasons.append(f"travelled {stroke:.2f} mm against a nominal {1e3 * nominal_length_m:.2f} mm "
                           f"(tolerance {cfg.length_tol_mm} mm): scale error")
    # straightness is judged on the trend: jitter is judged as noise, not twice
    r_tr = np.linalg.norm(uniform_filter1d(perp, ks, axis=0, mode="nearest"), axis=1)
    stats["cylinder_radius_trend_mm"] = float(r_tr.max())
    if float(r_tr.max()) > cfg.max_cylinder_mm:
        reasons.append(f"the smoothed line motion needs a cylinder of radius {r_tr.max():.2f} mm (limit "
                       f"{cfg.max_cylinder_mm} mm): the path is not straight")
    series.update({"along_mm": s_along, "dist_line_mm": r, "perp_mm": perp})


def _reasons(t, jumps, frozen, lost, stats, detection_limit, reasons, warnings, cfg):
    if jumps:
        reasons.append(f"{len(jumps)} jump(s): " + ", ".join(
            f"{e.size_mm:.1f} mm at {e.t_start - t[0]:.2f} s" if e.size_mm else f"{e.angle_deg:.2f} deg at "
            f"{e.t_start - t[0]:.2f} s" for e in jumps[:5]) + (" ..." if len(jumps) > 5 else ""))
    if stats["noise_rms_mm"] > cfg.max_noise_rms_mm:
        reasons.append(f"noise {stats['noise_rms_mm']:.2f} mm RMS above {cfg.max_noise_rms_mm} mm")
    if frozen:
        longest = max(e.t_end - e.t_start for e in frozen)
        if longest > cfg.max_frozen_s:
            reasons.append(f"{len(frozen)} frozen stretch(es), longest {longest:.2f} s: the tracker is occluded "
                           "or lost its base stations")
    if lost and stats["lost_total_s"] > cfg.max_frozen_s:
        reasons.append(f"tracking lost for {stats['lost_total_s']:.2f} s")
    if detection_limit > 5.0:
        warnings.append(f"noise too high to detect jumps below {detection_limit:.1f} mm")


def check_poses(t, T, valid, cfg, motion: str = "static", nominal_length_m: float | None = None) -> TrackerReport:
    """Analyse a pose stream. t (n,) s, T (n,4,4) T_tracking_tracker, valid (n,) bool; cfg TrackerCheckConfig.

    motion "static": tracker at rest; "linear": moved along a straight line (e.g. a robot's linear path)."""
    if motion not in ("static", "linear"):
        raise ScanmapError(f"tracker-check: unknown motion {motion!r} (static or linear)")
    t, T, valid, dt, dt_med = _prepare(t, T, valid)
    n, rate = len(t), 1.0 / dt_med
    warnings: list[str] = []
    lost, gaps, frozen, idx = _stream_events(t, T, valid, dt, dt_med, cfg)
    jumps, detection_limit, clean, rv_deg, steps, spikes, thr = _jumps(t, T, idx, rate, dt_med, motion, cfg, gaps,
                                                                       frozen, lost)
    tu = t[idx]
    stats, trend, hp = _noise_stats(tu, clean, rv_deg, rate, motion, cfg, idx, steps, spikes, frozen, lost, thr)
    series = {"t": tu - t[0], "p_mm": clean, "trend_mm": trend, "hp_mm": hp, "t0": float(t[0]),
              "events": jumps + frozen + lost}
    reasons: list[str] = []
    ks = max(3, int(round(cfg.smooth_s * rate)))
    if motion == "static":
        _static_verdict(tu, clean, trend, stats, series, reasons, warnings, ks, cfg)
    else:
        _linear_verdict(clean, stats, series, reasons, ks, nominal_length_m, cfg)
    _reasons(t, jumps, frozen, lost, stats, detection_limit, reasons, warnings, cfg)
    return TrackerReport(motion, n, float(t[-1] - t[0]), rate, stats, jumps, frozen, lost, gaps,
                         not reasons, reasons, warnings, detection_limit, series)


def format_summary(rep: TrackerReport) -> str:
    """Terminal table."""
    s = rep.stats
    rows = [("samples", f"{rep.n_samples} over {rep.duration_s:.1f} s at {rep.rate_hz:.1f} Hz"),
            ("noise std x/y/z", " / ".join(f"{v:.3f}" for v in s["noise_std_mm"]) + " mm"),
            ("noise RMS", f"{s['noise_rms_mm']:.3f} mm"),
            ("rotation noise", " / ".join(f"{v:.4f}" for v in s["rotation_noise_std_deg"]) + " deg")]
    if rep.motion == "static":
        ae = s["abs_error_mm"]
        st = s["settling_time_s"]
        rows += [("abs error", f"mean {ae['mean']:.3f}, rms {ae['rms']:.3f}, max {ae['max']:.3f} mm"),
                 ("drift", f"{s['drift_mm']:.3f} mm, final rate {s['final_drift_rate_mm_per_min']:.3f} mm/min"),
                 ("settling time", "not settled" if st is None else f"{st:.1f} s (within {s['settle_threshold_mm']} mm)")]
    else:
        rows += [("cylinder radius", f"max {s['cylinder_radius_mm']:.3f}, p99 {s['cylinder_radius_p99_mm']:.3f}, "
                                     f"smoothed {s['cylinder_radius_trend_mm']:.3f} mm"),
                 ("stroke", f"{s['stroke_mm']:.2f} mm" + (f" (nominal {s['nominal_length_mm']:.2f}, error "
                                                           f"{s['length_error_mm']:+.2f} mm)" if "nominal_length_mm" in s else "")),
                 ("path length", f"{s['path_length_mm']:.1f} mm")]
    rows += [("jumps", str(len(rep.jumps)) + f" (detection limit {rep.detection_limit_mm:.2f} mm)"),
             ("frozen", f"{len(rep.frozen)} stretch(es), {s['frozen_total_s']:.2f} s"),
             ("lost / gaps", f"{len(rep.lost)} / {len(rep.gaps)}")]
    w = max(len(a) for a, _ in rows)
    lines = [f"{a:<{w}}  {b}" for a, b in rows]
    for e in rep.jumps:
        lines.append(f"  jump {e.kind:5s} t={e.t_start - (rep.series.get('t0') or 0):8.3f} s  {e.size_mm:7.2f} mm "
                     f"{e.angle_deg:6.3f} deg {e.note}")
    for e in rep.frozen:
        lines.append(f"  frozen t={e.t_start - (rep.series.get('t0') or 0):8.3f} s for {e.t_end - e.t_start:.3f} s")
    lines.append("verdict: " + ("FIT for a scan" if rep.fit_for_scan else "NOT fit for a scan"))
    lines += [f"  - {r}" for r in rep.reasons]
    lines += [f"  warning: {wn}" for wn in rep.warnings]
    return "\n".join(lines)


def plot_report(rep: TrackerReport):
    """Matplotlib figures {name: Figure}: error over time and per-axis histograms (static), or distance to the
    fitted line and along-line position over time plus histograms (linear)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = rep.series
    t = s["t"]
    figs = {}
    fig, ax = plt.subplots(2 if rep.motion == "static" else 2, 1, figsize=(10, 6), sharex=True)
    if rep.motion == "static":
        ax[0].plot(t, s["err_mm"], lw=0.5, color="0.6", label="|p - mean|")
        ax[0].plot(t, s["dev_mm"], lw=1.5, color="C0", label="smoothed, from final position")
        ax[0].axhline(rep.stats["settle_threshold_mm"], color="C2", ls="--", lw=1, label="settle threshold")
        if rep.stats["settling_time_s"] is not None:
            ax[0].axvline(rep.stats["settling_time_s"], color="C2", lw=1)
        ax[0].set_ylabel("position error (mm)")
        for j, nm in enumerate("xyz"):
            ax[1].plot(t, s["p_mm"][:, j] - s["mean_mm"][j], lw=0.5, label=nm)
        ax[1].set_ylabel("deviation from mean (mm)")
    else:
        ax[0].plot(t, s["dist_line_mm"], lw=0.5, color="C0")
        ax[0].set_ylabel("distance to fitted line (mm)")
        ax[1].plot(t, s["along_mm"], lw=0.8, color="C1")
        ax[1].set_ylabel("position along the line (mm)")
    t0 = s["t0"]
    for e in s["events"]:
        for a in ax:
            if e.kind in ("frozen", "hold", "loss"):
                a.axvspan(e.t_start - t0, e.t_end - t0, color="C3" if e.kind == "loss" else "C4", alpha=0.2)
            else:
                a.axvline(e.t_start - t0, color="C3", lw=1, alpha=0.7)
    ax[0].legend(loc="upper right", fontsize=8) if rep.motion == "static" else None
    ax[1].legend(loc="upper right", fontsize=8) if rep.motion == "static" else None
    ax[-1].set_xlabel("time (s)")
    ax[0].set_title(f"tracker check ({rep.motion}): " + ("fit for a scan" if rep.fit_for_scan else "NOT fit for a scan")
                    + ("\n(red: jumps, taken out of the curves; shaded: frozen / lost)" if s["events"] else ""),
                    fontsize=10)
    fig.tight_layout()
    figs["error_over_time"] = fig

    fig, ax = plt.subplots(1, 3, figsize=(12, 3.5))
    for j, nm in enumerate("xyz"):
        d = s["hp_mm"][:, j]
        ax[j].hist(d, bins=60, color=f"C{j}")
        ax[j].set_title(f"{nm}: std {np.std(d):.3f} mm")
        ax[j].set_xlabel("deviation from the local trend (mm)")
    fig.tight_layout()
    figs["histograms"] = fig
    return figs


# ------------------------------------------------------------------------------ a reference tracker (issue 20)

def _spread_mm(p: np.ndarray) -> float:
    """RMS distance (mm) of positions p (n, 3) from their mean: everything counts, re-solves included."""
    return 1000 * float(np.sqrt(np.mean(np.sum((p - p.mean(axis=0)) ** 2, axis=1))))


def check_reference(ref, cam, cfg, ref_cfg, motion: str = "static") -> dict:
    """A reference tracker's stability and the relative pose's noise. ref, cam: PoseStreams (the
    reference's and the camera tracker's; cam may be None); cfg TrackerCheckConfig, ref_cfg ReferenceConfig;
    motion: how the camera's tracker moved during the check.

    The reference is diagnosed as a resting tracker (check_poses "static": drift, settling, jumps), then
    as pipelines.reference sees it: its tracking-frame segments, how far it moved, whether the poses
    stage would use it. With the camera's stream: the high-pass noise of the camera tracker's own pose and
    of its pose relative to the reference (running median of 0.1 s), and for a camera tracker at rest the
    spread of both over the whole recording, across re-solves (what the reference is for)."""
    from pipelines.reference import analyse_reference, relative_stream, stream_noise_m

    rep = check_poses(ref.t, ref.T_tracking_tracker, ref.valid, cfg, "static")
    out = {"stability": rep.to_dict(), "summary": format_summary(rep)}
    if cam is None or int(cam.valid.sum()) < 10:
        return out
    a = analyse_reference(ref, cam, ref_cfg, float(cam.t[cam.valid][0]))
    out.update(usable=a.used, reason=a.reason, analysis=a.to_dict())
    rate = 1.0 / max(float(np.median(np.diff(cam.t))), 1e-6)
    w = max(5, int(round(0.1 * rate)))
    rel = relative_stream(cam, a) if a.used else None
    noise = {"camera_noise_mm": 1000 * stream_noise_m(cam.positions[cam.valid], w)}
    if rel is not None:
        noise["relative_noise_mm"] = 1000 * stream_noise_m(rel.positions[rel.valid], w)
    if motion == "static":
        noise["camera_spread_mm"] = _spread_mm(cam.positions[cam.valid])
        if rel is not None:
            noise["relative_spread_mm"] = _spread_mm(rel.positions[rel.valid])
    out["relative"] = noise
    return out


def format_reference_summary(res: dict) -> str:
    """Terminal lines of check_reference's result."""
    s = res["stability"]["stats"]
    lines = ["reference tracker:",
             f"  noise RMS {s['noise_rms_mm']:.3f} mm, jumps {len(res['stability']['jumps'])}"
             + (f", drift {s['drift_mm']:.3f} mm" if "drift_mm" in s else "")]
    if "analysis" in res:
        a = res["analysis"]
        lines.append(f"  {len(a['segments'])} tracking frame(s), moved {a['moved_mm'] or 0:.2f} mm: "
                     + ("usable as a reference" if res["usable"] else "NOT usable") + f" ({res['reason']})")
    for k, v in res.get("relative", {}).items():
        lines.append(f"  {k.replace('_mm', '').replace('_', ' ')}: {v:.3f} mm")
    return "\n".join(lines)
