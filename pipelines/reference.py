"""A static reference tracker fixed in the cell (issue 20): camera poses relative to it.

When the base stations are re-solved after a loss of tracking, every tracker's pose moves by the
same change of tracking frame B (``T_tracking'_x = B T_tracking_x``), so the camera's tracker relative
to a reference that does not move, ``T_ref_tracker = inv(T_tracking_ref) T_tracking_tracker``, does not
change: the switching bias cancels without registration. Here:

- the reference's stream is cut into stretches at its own losses, holds and unreturned steps and at
  the ends of the camera's losses (the moments a re-solve happens); its jumps (scanmap.faults:
  step_edges, pair_jumps) and outlying samples are left out, and each stretch gets a robust pose;
- neighbouring stretches whose poses agree (within their noise, and within ``change_tol_mm`` at the
  camera) are one segment: one tracking frame;
- a change between segments is a change of tracking frame when a loss of the camera's tracking ends
  near it, or when the camera's own stream steps there by what the change predicts; otherwise the
  reference itself was moved;
- a reference whose smoothed position strays from its segment's pose by more than its noise (pushed,
  sliding, knocked) is reported and not used: the single-tracker path (registration) takes over;
- the camera's stream in the map frame: ``T_map_tracker = T_map_ref inv(T_k_ref) T_tracking_tracker``
  in segment k. The map stays the tracking frame in force at the first frame (as without a reference);
  ``T_map_ref``, the reference in it, is the exports' ``reference`` frame;
- what the reference cannot cancel, the camera tracker's own jitter, is taken off the frames' prior
  positions by local fits of the relative stream where the motion allows (smooth_priors), and the
  map is fused on a voxel grid fixed to the reference (grid_frame), so that two sessions of one cell
  sample its surfaces alike.
"""
from __future__ import annotations

import copy
import dataclasses
from dataclasses import asdict, dataclass, field

import numpy as np
from scipy.ndimage import median_filter
from scipy.spatial.distance import pdist
from scipy.spatial.transform import Rotation

from scanmap import geometry
from scanmap.config import Config, ReferenceConfig
from scanmap.errors import ScanmapError, warn
from scanmap.faults import FaultEvent, find_holds, find_losses, line_fit_at, pair_jumps, runs, step_edges
from scanmap.session import PoseStream

STEP_WINDOW = 12        # samples of the straight-line fits either side of a step (as pipelines.poses)


@dataclass
class ReferenceSegment:
    """One tracking frame as the reference saw it: its robust pose over its clean samples."""
    t_start: float                  # first and last clean sample
    t_end: float
    T_tracking_reference: np.ndarray  # (4, 4)
    samples: int
    noise_mm: float                 # RMS of the clean samples' distance to the pose (robust)
    noise_deg: float
    moved_mm: float = 0.0           # largest distance between two smoothed positions (smooth_s) of the segment
    move_tol_mm: float = 0.0        # moved_mm above this is a move: move_tol or the smoothed positions' own noise
    jitter_mm: float = 0.0          # RMS of the clean samples about their running median (smooth_s): the noise
    drift_mm_per_min: float = 0.0   # slope of a straight line through the clean positions
    change_mm: float = 0.0          # the change of frame from the previous segment, largest at the camera
    change_deg: float = 0.0
    cause: str = ""                 # why it starts a new frame: "camera loss", "camera step"
    t_change: float | None = None   # camera samples from this time on are in this frame
    _idx: np.ndarray = field(default=None, repr=False)    # the samples of its pose (robust_pose's inliers)
    _all: np.ndarray = field(default=None, repr=False)    # all its clean samples: the motion test's

    def to_dict(self) -> dict:
        d = {k: v for k, v in asdict(self).items() if not k.startswith("_")}
        d["T_tracking_reference"] = self.T_tracking_reference.tolist()
        return d


@dataclass
class ReferenceAnalysis:
    """What the poses stage did with the reference (the report's ``reference`` section)."""
    used: bool
    reason: str
    serial: str | None = None
    segments: list[ReferenceSegment] = field(default_factory=list)
    events: list[FaultEvent] = field(default_factory=list)
    noise_mm: float = float("nan")
    noise_deg: float = float("nan")
    moved_mm: float = 0.0
    jitter_mm: float = float("nan")
    T_map_reference: np.ndarray | None = None
    camera_smoothing: dict | None = None     # frame_shifts' summary (smooth_priors) when the reference was used

    def to_dict(self) -> dict:
        count = lambda kind: sum(e.kind == kind for e in self.events)
        return {"used": self.used, "reason": self.reason, "serial": self.serial,
                "noise_mm": _finite(self.noise_mm), "noise_deg": _finite(self.noise_deg),
                "moved_mm": _finite(self.moved_mm), "jitter_mm": _finite(self.jitter_mm), "jumps": count("jump"), "steps": count("step"),
                "losses": count("loss"), "frame_changes": max(0, len(self.segments) - 1),
                "segments": [s.to_dict() for s in self.segments], "events": [e.to_dict() for e in self.events],
                "T_map_reference": None if self.T_map_reference is None else self.T_map_reference.tolist(),
                "camera_smoothing": self.camera_smoothing}


def _finite(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


# ------------------------------------------------------------------------------------ the reference's poses

def _axis_sigma(x: np.ndarray) -> np.ndarray:
    """Robust per-axis standard deviation (MAD) of x (n, d) about its median."""
    return 1.4826 * np.median(np.abs(x - np.median(x, axis=0)), axis=0)


def stream_noise_m(p: np.ndarray, window: int) -> float:
    """Robust RMS (3D) jitter of a resting tracker's positions p (n, 3): deviations from a running
    median of `window` samples, so a slow drift or an offset does not count."""
    if len(p) < 5:
        return 0.0
    smooth = median_filter(p, size=(max(3, window), 1), mode="nearest")
    return float(np.sqrt(np.sum(_axis_sigma(p - smooth) ** 2)))


def robust_pose(T: np.ndarray, outlier_m: float) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Pose of a resting tracker from samples T (n, 4, 4): the mean of the samples within
    max(outlier_m, 5 noise) of the median position. Returns (T (4, 4), inliers (n,) bool, noise_m, noise_deg)."""
    p = T[:, :3, 3]
    med = np.median(p, axis=0)
    d = np.linalg.norm(p - med, axis=1)
    noise = float(np.sqrt(np.sum(_axis_sigma(p) ** 2)))
    inl = d <= max(outlier_m, 5 * noise)
    R = Rotation.from_matrix(T[inl, :3, :3])
    R_mean = R.mean()
    ang = np.degrees(np.linalg.norm((R_mean.inv() * R).as_rotvec(), axis=1))
    return (geometry.make_T(R_mean.as_matrix(), p[inl].mean(axis=0)), inl,
            float(np.sqrt(np.sum(_axis_sigma(p[inl]) ** 2))), float(1.4826 * np.median(ang)))


def _reference_faults(ref: PoseStream, cfg: ReferenceConfig, jump_max_s: float):
    """(clean (n,) bool, events, break times) of the reference's stream: its losses, holds, jumps and
    unreturned steps found with scanmap.faults; breaks are where a new tracking frame may begin."""
    t, T, valid = ref.t, ref.T_tracking_tracker, ref.valid
    rate = 1.0 / max(float(np.median(np.diff(t))), 1e-6) if len(t) > 1 else 1.0
    noise = stream_noise_m(ref.positions[valid], int(cfg.smooth_s * rate))
    thr = max(cfg.jump_step_mm / 1000, 4 * noise)
    losses = find_losses(t, valid)
    holds = find_holds(t, T, valid)
    exclude = [(e.t_start, e.t_end) for e in losses + holds]
    edges = step_edges(t, ref.positions, valid, thr, STEP_WINDOW, exclude)
    pairs, single = pair_jumps(t, edges, jump_max_s, 1.5 * thr)
    clean = valid.copy()
    for e in holds:
        clean[e.i_start + 1:e.i_end + 1] = False
    step_of = dict(edges)
    events = losses + holds
    pairs = [(int(i), int(j)) for i, j in pairs]
    single = [int(i) for i in single]
    for i, j in pairs:
        clean[i:j] = False
        events.append(FaultEvent("jump", float(t[i - 1]), float(t[j]), i - 1, j,
                                 float(1000 * np.linalg.norm(step_of[i]))))
    for i in single:
        events.append(FaultEvent("step", float(t[i - 1]), float(t[i]), i - 1, i,
                                 float(1000 * np.linalg.norm(step_of[i]))))
    breaks = [e.t_end for e in losses + holds] + [float(t[i]) for i in single]
    return clean, sorted(events, key=lambda e: e.t_start), breaks


def _segment(T: np.ndarray, t: np.ndarray, idx: np.ndarray, cfg: ReferenceConfig) -> ReferenceSegment:
    T_est, inl, noise_m, noise_deg = robust_pose(T[idx], cfg.outlier_mm / 1000)
    keep = idx[inl]
    return ReferenceSegment(float(t[keep[0]]), float(t[keep[-1]]), T_est, len(keep), 1000 * noise_m, noise_deg,
                            _idx=keep, _all=idx)


def _standard_error(seg: ReferenceSegment) -> tuple[float, float]:
    """Standard errors (mm, deg) of a segment's pose; the jitter is correlated over ~20 ms, so one
    sample in five counts as independent."""
    n_eff = max(1.0, seg.samples / 5.0)
    return seg.noise_mm / np.sqrt(n_eff), seg.noise_deg / np.sqrt(n_eff)


def frame_change(T_a: np.ndarray, T_b: np.ndarray, p_cam: np.ndarray) -> tuple[np.ndarray, float, float, float]:
    """The change of tracking frame B = T_b inv(T_a) between two poses of the resting reference, its
    largest displacement (mm) of the camera positions p_cam (k, 3), its displacement of the reference
    (mm) and its angle (deg)."""
    B = T_b @ geometry.invert(T_a)
    at_cam = np.linalg.norm(geometry.transform_points(B, p_cam) - p_cam, axis=1) if len(p_cam) else np.zeros(1)
    d_ref = 1000 * float(np.linalg.norm(T_b[:3, 3] - T_a[:3, 3]))
    ang = float(np.degrees(np.linalg.norm(Rotation.from_matrix(B[:3, :3]).as_rotvec())))
    return B, 1000 * float(at_cam.max(initial=0.0)), d_ref, ang


def _motion(seg: ReferenceSegment, T: np.ndarray, t: np.ndarray, cfg: ReferenceConfig,
            jump_max_s: float) -> list[FaultEvent]:
    """Fill the segment's jitter, drift and moved_mm: the largest distance between two of its smoothed
    positions (windows of smooth_s), so a push anywhere in the segment counts in full. An excursion
    beyond move_tol_mm that returns within jump_max_s and touches neither end of the segment is a
    jump too small for the step test: returned as an event, not counted as a move. All the segment's
    clean samples count, not only its pose's inliers: a push of more than outlier_mm would leave the
    samples before it out of the pose and hide itself."""
    idx = seg._all
    p = T[idx, :3, 3]
    ts = t[idx]
    # windows of smooth_s, or of 60 samples at low rates (the median of fewer wanders with the jitter)
    win_s = max(cfg.smooth_s, 60 * float(np.median(np.diff(ts))) if len(ts) > 1 else cfg.smooth_s)
    # equal windows over the segment: no tail window of a few samples, whose median is as noisy as they are
    k = max(1, int(round((ts[-1] - ts[0]) / win_s)))
    win_s = max((ts[-1] - ts[0]) / k, 1e-9)
    bins = np.minimum(np.floor((ts - ts[0]) / win_s).astype(int), k - 1)
    counts = np.bincount(bins)
    per_window = max(3, int(np.median(counts[counts > 0])))
    seg.jitter_mm = 1000 * stream_noise_m(p, per_window)
    if ts[-1] - ts[0] > 2 * cfg.smooth_s:
        slope = np.polyfit(ts - ts[0], p, 1)[0]
        seg.drift_mm_per_min = 60_000 * float(np.linalg.norm(slope))
    # a window of a few samples (a gap of the stream's) has a median as noisy as those few: not a full one
    full = np.flatnonzero(counts >= max(3, per_window // 2))
    if not len(full):
        return []
    centres = np.asarray([np.median(p[bins == b], axis=0) for b in full])
    dev = 1000 * np.linalg.norm(centres - np.median(centres, axis=0), axis=1)
    seg.move_tol_mm = max(cfg.move_tol_mm, _diameter_noise_mm(centres, _centre_noise_mm(p, bins, full),
                                                              seg.jitter_mm, per_window))
    tol = seg.move_tol_mm
    persistent = np.ones(len(dev), bool)
    events = []
    for a, b in runs(dev > tol):
        t0, t1 = ts[0] + full[a] * win_s, ts[0] + (full[b - 1] + 1) * win_s
        if a > 0 and b < len(dev) and t1 - t0 <= jump_max_s:
            persistent[a:b] = False
            events.append(FaultEvent("jump", float(t0), float(t1), size_mm=float(dev[a:b].max()),
                                     note="smoothed excursion below the step threshold"))
    # the diameter of the smoothed positions: a push counts in full wherever the median falls
    c = centres[persistent][:: max(1, int(persistent.sum()) // 1500)]
    seg.moved_mm = 1000 * float(pdist(c).max(initial=0.0)) if len(c) > 1 else 0.0
    return events


def _line_end(t: np.ndarray, p: np.ndarray, t_at: float, tau_s: float) -> tuple[np.ndarray, float]:
    """Straight-line fit of positions p (k, 3) at times t (k,) evaluated at t_at: (value (3,), its
    standard error (m, 3D) from the residuals, the jitter's correlation over tau_s counted as _local_fit
    does)."""
    value, rms, var = _local_fit(t - t_at, p, tau_s, degree=1)
    return value, rms * np.sqrt(var)


def _moved_across(prev: ReferenceSegment, seg: ReferenceSegment, T: np.ndarray, t: np.ndarray,
                  cfg: ReferenceConfig) -> str | None:
    """A push that straddles a change of tracking frame: each segment holds a part of it, under its own
    tolerance (simulator seeds 7 and 12 at 12 frames, 5 mm pushed across the camera's regain). The
    change is estimated from the two segments' poses, which take the step between their means; with
    seg's samples brought into prev's frame by it, a resting reference is one still stretch, while a
    push, continuous across the re-solve, now steps back there by the part of it between the means.
    Measured as step_edges does, by straight lines through smooth_s of samples either side extrapolated
    to the middle of the gap; a step beyond 3 of its standard errors (and move_tol_mm) is a move. A
    message, or None."""
    a_idx, b_idx = prev._all, seg._all
    a_idx = a_idx[t[a_idx] >= t[a_idx[-1]] - cfg.smooth_s]
    b_idx = b_idx[t[b_idx] <= t[b_idx[0]] + cfg.smooth_s]
    if len(a_idx) < 6 or len(b_idx) < 6:
        return None
    t_c = 0.5 * (t[a_idx[-1]] + t[b_idx[0]])
    B_inv = prev.T_tracking_reference @ geometry.invert(seg.T_tracking_reference)
    p_a, se_a = _line_end(t[a_idx], T[a_idx, :3, 3], t_c, cfg.camera_jitter_tau_s)
    p_b, se_b = _line_end(t[b_idx], geometry.transform_points(B_inv, T[b_idx, :3, 3]), t_c,
                           cfg.camera_jitter_tau_s)
    step_mm = 1000 * float(np.linalg.norm(p_b - p_a))
    tol = max(cfg.move_tol_mm, 3000 * float(np.hypot(se_a, se_b)) + 2 * float(np.hypot(_standard_error(prev)[0],
                                                                                        _standard_error(seg)[0])))
    if step_mm <= tol:
        return None
    return (f"it moved {step_mm:.1f} mm across the change of frame at t = {t_c:.2f} s "
            f"(tolerance {tol:.2f} mm): a push over a re-solve")


def _centre_noise_mm(p: np.ndarray, bins: np.ndarray, full: np.ndarray) -> float:
    """3D RMS noise (mm) of a window's median position, measured: half the robust scatter of the
    difference between the medians of each full window's first and second half of samples (each half
    has twice the centre's variance). It holds whatever the jitter's spectrum and the stream's rate, and
    a push touches only the few windows it spans. nan with fewer than 3 windows of 6 samples."""
    d = []
    for b in full:
        sel = np.flatnonzero(bins == b)
        h = len(sel) // 2
        if h >= 3:
            d.append(np.median(p[sel[:h]], axis=0) - np.median(p[sel[h:2 * h]], axis=0))
    if len(d) < 3:
        return float("nan")
    return 1000 * float(np.sqrt(np.sum(_axis_sigma(np.asarray(d)) ** 2))) / 2


def _diameter_noise_mm(centres: np.ndarray, centre_mm: float, jitter_mm: float, per_window: int) -> float:
    """How far apart k smoothed positions (k, 3) of a resting tracker lie by their noise alone, grown
    with k as the largest of k^2 / 2 distances does. Their scatter: centre_mm, each window's own
    (_centre_noise_mm), or where there are enough windows to see it, their consecutive differences if
    larger (a slow wander of real trackers; a push is one difference among many). Fewer than 8 windows:
    a push over the whole segment would be most of its differences and hide itself. Without centre_mm
    (nan: windows of too few samples), the median of per_window samples of the high-pass jitter (3D
    RMS, mm; one sample in five taken as independent, the ~20 ms correlation of a 250 Hz stream: at
    60 Hz that put the tolerance 1.6 mm over a still reference's 0.4-0.6 mm, at 500 Hz under it)."""
    k = len(centres)
    if k < 2:
        return 0.0
    sigma = centre_mm if np.isfinite(centre_mm) else 1.2533 * jitter_mm / np.sqrt(max(1.0, per_window / 5.0))
    if k >= 8:
        d = 1.4826 * np.median(np.abs(np.diff(centres, axis=0)), axis=0) / np.sqrt(2)
        sigma = max(sigma, 1000 * float(np.sqrt(np.sum(d ** 2))))
    return float(sigma * 2.5 * np.sqrt(np.log(k) + 1))


def _refit_without(seg: ReferenceSegment, T: np.ndarray, t: np.ndarray, events: list[FaultEvent],
                   cfg: ReferenceConfig) -> None:
    """The segment's pose again, without the samples of its excursions (in place)."""
    ts = t[seg._idx]
    keep = np.ones(len(ts), bool)
    for e in events:
        keep &= ~((ts >= e.t_start) & (ts < e.t_end))
    if keep.sum() >= cfg.min_samples:
        T_est, inl, noise_m, noise_deg = robust_pose(T[seg._idx[keep]], cfg.outlier_mm / 1000)
        seg.T_tracking_reference, seg.noise_mm, seg.noise_deg = T_est, 1000 * noise_m, noise_deg
        seg._idx = seg._idx[keep][inl]
        seg.samples = len(seg._idx)


# ------------------------------------------------------------------------------ changes of tracking frame

def _camera_step(cam: PoseStream, t_a: float, t_b: float, B: np.ndarray, cfg: ReferenceConfig):
    """A step of the camera's stream in [t_a, t_b] (the reference's gap) that agrees with the change of
    frame B: (time the camera enters the new frame, its step mm) or None."""
    sel = np.flatnonzero((cam.t >= t_a - 0.3) & (cam.t <= t_b + 0.3))
    if len(sel) < 2 * 3:
        return None
    t, p, valid = cam.t[sel], cam.positions[sel], cam.valid[sel]
    ok = np.flatnonzero(valid)
    before = ok[t[ok] <= t_a]
    if len(before) < 3:
        return None
    p0 = line_fit_at(t[before[-STEP_WINDOW:]], p[before[-STEP_WINDOW:]], t_a)
    pred = geometry.transform_points(B, p0[None])[0] - p0
    tol = max(cfg.explain_tol_mm / 1000, 0.3 * float(np.linalg.norm(pred)))
    if np.linalg.norm(pred) < 2 * tol:
        return None     # a step this small in a moving camera's stream is not evidence either way
    best = None
    for i, step in step_edges(t, p, valid, 0.5 * float(np.linalg.norm(pred)), STEP_WINDOW):
        err = float(np.linalg.norm(step - pred))
        if t_a - 0.05 <= t[i] <= t_b + 0.05 and err <= tol and (best is None or err < best[2]):
            best = (float(t[i]), 1000 * float(np.linalg.norm(step)), err)
    return None if best is None else best[:2]


def _explain(prev: ReferenceSegment, seg: ReferenceSegment, cam: PoseStream, cam_losses: list[FaultEvent],
             B: np.ndarray, cfg: ReferenceConfig) -> str | None:
    """Why the tracking frame changed between two segments: sets seg.t_change and returns the cause, or
    None when nothing in the camera's stream explains it (then the reference itself moved)."""
    w = cfg.regain_window_s
    near = [e for e in cam_losses if prev.t_end - w <= e.t_end <= seg.t_start + w]
    if near:
        # the re-solve comes with the camera's regain: its samples from then on are in the new frame
        seg.t_change = min(near, key=lambda e: abs(e.t_end - seg.t_start)).t_end
        return "camera loss"
    step = _camera_step(cam, prev.t_end, seg.t_start, B, cfg)
    if step is not None:
        seg.t_change = step[0]
        return "camera step"
    return None


def _segments(ref: PoseStream, cam: PoseStream, clean: np.ndarray, breaks: list[float], cfg: ReferenceConfig,
              p_cam: np.ndarray) -> tuple[list[ReferenceSegment], list[str]]:
    """Merge the reference's clean stretches into segments (tracking frames); problems found (a change
    nothing explains) are returned as messages."""
    t, T = ref.t, ref.T_tracking_tracker
    cam_losses = find_losses(cam.t, cam.valid)
    cuts = np.asarray(sorted(set(breaks) | {e.t_end for e in cam_losses}), float)
    piece = np.searchsorted(cuts, t, side="right")
    pieces = [idx for k in np.unique(piece[clean]) if len(idx := np.flatnonzero(clean & (piece == k))) >= cfg.min_samples]
    segs: list[ReferenceSegment] = []
    problems: list[str] = []
    for idx in pieces:
        seg = _segment(T, t, idx, cfg)
        if not segs:
            segs.append(seg)
            continue
        prev = segs[-1]
        B, at_cam, d_ref, ang = frame_change(prev.T_tracking_reference, seg.T_tracking_reference, p_cam)
        (se_pa, se_ra), (se_pb, se_rb) = _standard_error(prev), _standard_error(seg)
        se_p, se_r = np.hypot(se_pa, se_pb), np.hypot(se_ra, se_rb)
        same = at_cam < cfg.change_tol_mm or (d_ref < 4 * se_p and ang < 4 * se_r)
        cause = None if same else _explain(prev, seg, cam, cam_losses, B, cfg)
        if same or (cause is None and at_cam <= cfg.move_tol_mm):
            # one frame; an unexplained change this small is the reference's wander, not a move
            merged = _segment(T, t, np.concatenate([prev._all, seg._all]), cfg)   # the same frame
            merged.change_mm, merged.change_deg, merged.cause, merged.t_change = (
                prev.change_mm, prev.change_deg, prev.cause, prev.t_change)
            segs[-1] = merged
            continue
        if cause is None:
            problems.append(f"it moved by {d_ref:.1f} mm / {ang:.2f} deg between t = {prev.t_end:.2f} s and "
                            f"{seg.t_start:.2f} s while the camera's tracker kept its frame")
            seg.t_change = 0.5 * (prev.t_end + seg.t_start)
            cause = "reference moved"
        seg.change_mm, seg.change_deg, seg.cause = at_cam, ang, cause
        segs.append(seg)
    return segs, problems


# -------------------------------------------------------------------------------------------- the stage

def analyse_reference(ref: PoseStream, cam: PoseStream, cfg: ReferenceConfig, t_first: float,
                      jump_max_s: float = 3.0, serial: str | None = None) -> ReferenceAnalysis:
    """The reference's segments, faults and stability, and whether the camera's poses can be taken
    relative to it. ref, cam: raw streams (T_tracking_reference, T_tracking_tracker); t_first: the first
    frame's time (its tracking frame is the map)."""
    if len(ref) == 0 or int(ref.valid.sum()) < cfg.min_samples:
        return ReferenceAnalysis(False, f"the reference stream has {int(ref.valid.sum())} valid samples", serial)
    clean, events, breaks = _reference_faults(ref, cfg, jump_max_s)
    p_cam = cam.positions[cam.valid][:: max(1, int(cam.valid.sum()) // 2000)]
    segs, problems = _segments(ref, cam, clean, breaks, cfg, p_cam)
    out = ReferenceAnalysis(False, "", serial, segs, events)
    if not segs:
        out.reason = f"no stretch of {cfg.min_samples} clean reference samples"
        return out
    for s in segs:
        excursions = _motion(s, ref.T_tracking_tracker, ref.t, cfg, jump_max_s)
        if excursions:
            _refit_without(s, ref.T_tracking_tracker, ref.t, excursions, cfg)
        events += excursions
    out.events = sorted(events, key=lambda e: e.t_start)
    w = np.array([s.samples for s in segs], float)
    out.noise_mm = float(np.sqrt(np.average([s.noise_mm ** 2 for s in segs], weights=w)))
    out.noise_deg = float(np.sqrt(np.average([s.noise_deg ** 2 for s in segs], weights=w)))
    out.moved_mm = max(s.moved_mm for s in segs)
    out.jitter_mm = float(np.sqrt(np.average([s.jitter_mm ** 2 for s in segs], weights=w)))
    moving = [s for s in segs if s.moved_mm > s.move_tol_mm]
    if not moving:
        across = [_moved_across(a, b, ref.T_tracking_tracker, ref.t, cfg) for a, b in zip(segs, segs[1:])]
        problems += [m for m in across if m]
    if moving:
        s = max(moving, key=lambda s: s.moved_mm)
        tol = s.move_tol_mm
        problems.append(f"its smoothed position moved {s.moved_mm:.1f} mm between t = "
                        f"{s.t_start:.2f} s and {s.t_end:.2f} s (noise {out.jitter_mm:.2f} mm, tolerance {tol:.2f} mm)")
    if problems:
        out.reason = "the reference moved: " + "; ".join(problems)
        return out
    k0 = int(np.searchsorted(_change_times(segs), t_first, side="right"))
    out.T_map_reference = segs[k0].T_tracking_reference.copy()
    out.used = True
    out.reason = f"{len(segs)} tracking frame(s), noise {out.jitter_mm:.2f} mm, moved at most {out.moved_mm:.2f} mm"
    return out


def _change_times(segs: list[ReferenceSegment]) -> np.ndarray:
    """Times from which camera samples are in segment 1, 2, ... ((len(segs) - 1,))."""
    return np.asarray([s.t_change for s in segs[1:]], float)


def relative_stream(cam: PoseStream, analysis: ReferenceAnalysis) -> PoseStream:
    """The camera's tracker in the map frame, through the reference: T_map_ref inv(T_k_ref) T_tracking_tracker."""
    k = np.searchsorted(_change_times(analysis.segments), cam.t, side="right")
    T_map_tracking = np.stack([analysis.T_map_reference @ geometry.invert(s.T_tracking_reference)
                               for s in analysis.segments])
    return PoseStream(cam.t, T_map_tracking[k] @ cam.T_tracking_tracker, cam.valid)


# ------------------------------------------------------------------------ the camera's jitter at its frames

def _fault_pieces(stream: PoseStream, cuts: np.ndarray, poses_cfg) -> tuple[np.ndarray, np.ndarray]:
    """(piece (n,) int, usable (n,) bool) of a camera stream: pieces between its faults (holds, losses,
    jumps' and steps' edges, as the poses stage finds them) and the times `cuts` (samples from a cut on
    are in a new piece); usable: valid and not held."""
    from .poses import analyse_stream      # the poses stage's own reading of the stream: the same faults

    events = analyse_stream(stream, poses_cfg)[1]
    after = np.sort([e.t_start for e in events])          # a new piece after an event's first sample
    before = np.sort(np.concatenate([[e.t_end for e in events], cuts]))   # ... and from its end on
    piece = np.searchsorted(after, stream.t, side="left") + np.searchsorted(before, stream.t, side="right")
    usable = stream.valid.copy()
    for e in events:
        if e.kind in ("frozen", "hold", "imu"):
            usable[(stream.t > e.t_start) & (stream.t < e.t_end)] = False
    return piece, usable


def _local_fit(dt: np.ndarray, p: np.ndarray, tau_s: float, degree: int = 2) -> tuple[np.ndarray, float, float]:
    """Polynomial fit (quadratic unless degree says) of positions p (k, 3) at times dt (k,) s about the
    sample to smooth (dt = 0): (its value at 0 (3,), residual RMS (m, 3D), variance of the value relative
    to one sample's). The jitter is correlated over ~tau_s: samples closer than 2 tau_s count as one in
    the variance."""
    X = np.vander(dt, degree + 1, increasing=True)
    beta, *_ = np.linalg.lstsq(X, p, rcond=None)
    res = p - X @ beta
    rms = float(np.sqrt(np.sum(res ** 2) / max(1, len(dt) - degree - 1)))
    v_white = float(np.linalg.inv(X.T @ X)[0, 0])
    n_eff = min(len(dt), 1.0 + (dt.max() - dt.min()) / (2 * tau_s))
    return beta[0], rms, v_white * len(dt) / n_eff


def _widest_agreeing(fits: list, kappa: float = 2.0) -> np.ndarray | None:
    """The value of the widest of the fits (widest first; (value, rms, variance factor) or None) that
    agrees with every narrower one within kappa of the narrower one's standard error (Lepski's rule: a
    motion the wide window cannot follow moves its value away from the narrow windows'), and is less
    noisy than the raw sample; None: keep the sample."""
    for k, f in enumerate(fits):
        if f is None or f[2] >= 1.0:
            continue
        if all(g is None or np.linalg.norm(f[0] - g[0]) <= kappa * g[1] * np.sqrt(g[2]) for g in fits[k + 1:]):
            return f[0]
    return None


def frame_shifts(stream: PoseStream, t_frames: np.ndarray, cuts: np.ndarray, cfg: ReferenceConfig,
                 poses_cfg) -> tuple[np.ndarray, dict]:
    """(m, 3) m: how far a local quadratic fit of the camera stream's positions (in the map frame) at
    each time t_frames (m,) lies from the stream's linear interpolation there, zero where it is not
    used, and a summary. Fits over the samples of the frame's piece (_fault_pieces) within
    +-camera_smooth_s, or a half or a quarter of it where the motion moves the wider fit away from the
    narrower ones; none where every fit would be noisier than the raw samples (e.g. at a piece's end:
    _widest_agreeing), where its residuals are thrice the usual (a fault the poses stage did not cut),
    or at a frame between two pieces. What a reference cannot cancel is the camera tracker's own
    per-sample jitter; its drift and its own faults stay. Orientations are left (their jitter moves
    the camera by hundredths of a mm at the tracker's lever)."""
    h0, n, m = cfg.camera_smooth_s, len(stream), len(t_frames)
    shift = np.zeros((m, 3))
    info = {"window_s": 2 * h0, "frames_fitted": 0, "frames": int(m), "median_shift_mm": 0.0}
    if h0 <= 0 or n < 8 or not m:
        return shift, info
    piece, usable = _fault_pieces(stream, cuts, poses_cfg)
    i_hi = np.clip(np.searchsorted(stream.t, t_frames), 1, n - 1)
    inside = usable[i_hi - 1] & usable[i_hi] & (piece[i_hi - 1] == piece[i_hi])
    inside &= (t_frames >= stream.t[0]) & (t_frames <= stream.t[-1])
    levels = [h0, h0 / 2, h0 / 4]
    fits = {}       # (frame, level) -> (value, rms, variance factor)
    for k, h in enumerate(levels):
        for f in np.flatnonzero(inside):
            lo, hi = np.searchsorted(stream.t, [t_frames[f] - h, t_frames[f] + h], side="left")
            sel = lo + np.flatnonzero(usable[lo:hi + 1] & (piece[lo:hi + 1] == piece[i_hi[f]]))
            sel = sel[stream.t[sel] <= t_frames[f] + h]
            if len(sel) >= 6:
                fits[f, k] = _local_fit(stream.t[sel] - t_frames[f], stream.positions[sel], cfg.camera_jitter_tau_s)
    usual = [np.median([x[1] for (_, kk), x in fits.items() if kk == k] or [np.inf]) for k in range(len(levels))]
    fits = {key: x for key, x in fits.items() if x[1] <= 3 * usual[key[1]]}
    p_raw = stream.at(t_frames)[0][:, :3, 3]
    for f in np.flatnonzero(inside):
        value = _widest_agreeing([fits.get((f, k)) for k in range(len(levels))])
        if value is not None:
            shift[f] = value - p_raw[f]
    moved = np.linalg.norm(shift, axis=1) > 0
    info.update(frames_fitted=int(moved.sum()),
                median_shift_mm=1000 * float(np.median(np.linalg.norm(shift[moved], axis=1))) if moved.any() else 0.0)
    return shift, info


def smooth_priors(priors, session, analysis: ReferenceAnalysis | None, cfg: Config):
    """The poses stage's priors (pipelines.poses.PriorPoses) with the camera tracker's jitter taken off
    their positions (frame_shifts) when the session's poses are relative to a used reference: what
    is left of the error after a loss is that jitter. The stream itself is left alone, so the poses
    stage and registration read the same faults and segments (moving samples of it changed the step
    test's verdict on a 4 mm jump: simulate --seed 2052 --reference, a segment registration then
    mis-corrected by 7-15 mm). Frames without a pose or in a hold keep theirs."""
    if analysis is None or not analysis.used:
        return priors
    t_frames = priors.t + priors.time_offset_s
    shift, analysis.camera_smoothing = frame_shifts(session.poses, t_frames, _change_times(analysis.segments),
                                                    cfg.reference, cfg.poses)
    ok = ~priors.flags["invalid"] & ~priors.flags["frozen"]
    T = priors.T_world_camera.copy()
    T[ok, :3, 3] += shift[ok]
    return dataclasses.replace(priors, T_world_camera=T)


def apply_reference(session, cfg: Config):
    """The session as the poses stage should see it: with its camera poses relative to the reference
    tracker when it has a usable one ([reference], issue 20), else unchanged. Returns (session view,
    ReferenceAnalysis or None when the session has no reference). A reference that moved is reported
    (warning) and not used; ``--frame reference`` without a usable reference is an error."""
    ref = session.reference_poses
    wants_frame = cfg.obstacles.frame == "reference"
    if ref is None or not cfg.reference.enabled:
        if wants_frame:
            raise ScanmapError(f"{session.name}: frame reference needs a reference tracker (poses_reference.csv"
                               + (")" if ref is None else " and [reference] enabled = true)"))
        return session, None
    t_first = float(session.frames[0].t) if session.frames else 0.0
    serial = (session.meta.get("reference") or {}).get("serial") if isinstance(session.meta, dict) else None
    analysis = analyse_reference(ref, session.poses, cfg.reference, t_first, cfg.poses.jump_max_s, serial)
    if not analysis.used:
        if wants_frame:
            raise ScanmapError(f"{session.name}: frame reference: the reference tracker is not usable ({analysis.reason})")
        warn(f"{session.name}: reference tracker not used ({analysis.reason}); the camera's tracker alone gives the poses")
        return session, analysis
    view = copy.copy(session)
    view.poses = relative_stream(session.poses, analysis)
    view.T_map_reference = analysis.T_map_reference
    return view, analysis


def T_reference_map(session) -> np.ndarray:
    """(4, 4) the reference tracker's frame <- map, for exports in frame "reference"; raises when the
    session's poses were not taken relative to a reference."""
    T = session.T_map_reference
    if T is None:
        raise ScanmapError(f"{session.name}: frame reference needs a usable reference tracker (poses_reference.csv)")
    return geometry.invert(T)


def grid_frame(session, cfg: ReferenceConfig) -> np.ndarray | None:
    """(4, 4) T_reference_map, the frame the fusion's voxel grid is fixed to when the session's poses
    were taken relative to a reference tracker and [reference] fixed_grid (else None: the map frame's
    own grid). Fused each in its own map frame, two sessions of one cell sample a surface at points
    up to half a voxel apart."""
    T = getattr(session, "T_map_reference", None)
    return None if T is None or not cfg.fixed_grid else geometry.invert(T)
