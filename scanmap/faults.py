"""The one vocabulary of tracker-stream faults: what a jump, a hold and a loss are, one event type and
one convention for runs. Used by the reconstruction's stream analysis (pipelines.poses), the tracker
diagnostics (pipelines.tracker_check) and the recorder's live monitor (devices.recorder).

Definitions (on the raw stream of T_tracking_tracker samples):
- loss: a run of samples flagged invalid;
- hold: valid samples whose *position* repeats (within ``HOLD_TOL_M``) for at least a minimum time.
  A tracker that lost its base stations may keep integrating its gyro, so the orientation may keep
  moving: kind "hold" when it does, "frozen" when the orientation repeats too;
- dead reckoning ("imu"): valid samples whose position moves without the optical jitter (third
  differences over the sample number far below the stream's own, see ``smooth_pairs``): a pose
  integrated from the IMU, which drifts centimetres per second;
- step: a sample-to-sample position change that departs from the local motion by more than a threshold
  (the motion is predicted by the median of the neighbouring steps); a step that a later step of the
  opposite sign cancels is a jump (a transient offset), an unreturned step a possible change of frame.
Everything here is a hint: the reconstruction confirms or rejects it with the depth.

Runs are (start, end_exclusive) index pairs everywhere.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

HOLD_TOL_M = 1e-6          # a live optical solution never repeats its position this closely
SMOOTH_TOL_M = 2e-6        # third differences of a dead-reckoned position (no optical jitter): the floor
SMOOTH_REL = 0.1           # ... and relative to the stream's median (its jitter): 0.1 of it is chance 1 in 300
SMOOTH_MIN_WINDOWS = 3     # consecutive 4-sample windows that must all be smooth
SMOOTH_MAX_SPAN = 6        # ... each spanning at most this many nominal intervals (3 samples dropped)
SMOOTH_BLIP = 4            # ... where a sample's 4 windows between smooth ones may be a time-stamp blip
HOLD_KINDS = ("frozen", "hold", "imu")


@dataclass
class FaultEvent:
    """One fault of a pose stream. kind: "jump" | "step" | "spike" | "frozen" | "hold" | "imu" | "loss" |
    "gap"; times in seconds; i_start / i_end (inclusive) index the stream (-1 = not known)."""

    kind: str
    t_start: float
    t_end: float
    i_start: int = -1
    i_end: int = -1
    size_mm: float = 0.0
    angle_deg: float = 0.0
    note: str = ""

    @property
    def magnitude_m(self) -> float:
        return self.size_mm / 1000.0

    def to_dict(self) -> dict:
        d = asdict(self)
        d["magnitude_m"] = self.magnitude_m
        return d


def runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Runs of True in a (n,) bool mask as (start, end_exclusive) index pairs."""
    m = np.concatenate([[False], np.asarray(mask, bool), [False]]).astype(np.int8)
    d = np.diff(m)
    return [(int(a), int(b)) for a, b in zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1))]


def position_held(p_prev: np.ndarray, p: np.ndarray, tol: float = HOLD_TOL_M) -> np.ndarray:
    """True where position p (.., 3) repeats p_prev (.., 3) within tol: no live optical solution."""
    return np.linalg.norm(np.asarray(p, float) - np.asarray(p_prev, float), axis=-1) <= tol


def is_jump_step(step_m: float, dt_s: float, jump_m: float, jump_mps: float) -> bool:
    """A single step too large and too fast for a hand-held camera (the live monitor's test)."""
    return bool(step_m > jump_m and step_m / max(dt_s, 1e-4) > jump_mps)


def find_losses(t: np.ndarray, valid: np.ndarray, inner_only: bool = True) -> list[FaultEvent]:
    """Runs of invalid samples. Times: the last valid sample before to the first valid one after
    (inner_only: only runs with valid samples on both sides)."""
    n = len(t)
    out = []
    for a, b in runs(~np.asarray(valid, bool)):
        if inner_only and (a == 0 or b >= n):
            continue
        t0 = float(t[a - 1]) if a > 0 else float(t[a])
        t1 = float(t[b]) if b < n else float(t[b - 1])
        out.append(FaultEvent("loss", t0, t1, a, b - 1, note=f"{b - a} invalid samples"))
    return out


def find_holds(t: np.ndarray, T: np.ndarray, valid: np.ndarray, min_s: float = 0.06, min_samples: int = 3,
               pos_tol_m: float = HOLD_TOL_M, rot_tol: float = 1e-9, smooth_tol_m: float = SMOOTH_TOL_M,
               dead_reckoning: bool = True) -> list[FaultEvent]:
    """Holds of valid samples of a stream t (n,), T (n, 4, 4), valid (n,): "frozen" (position and
    orientation repeat), "hold" (position repeats, orientation moves) and, with dead_reckoning, "imu"
    (position moves without optical jitter). Each event spans the last live sample before the hold
    (i_start) to the last held sample (i_end); t_end is the time of the next live sample."""
    t = np.asarray(t, float)
    n = len(t)
    if n < 3:
        return []
    valid = np.asarray(valid, bool)
    p = T[:, :3, 3]
    pair_ok = valid[1:] & valid[:-1] & np.all(np.isfinite(p[1:]), axis=1) & np.all(np.isfinite(p[:-1]), axis=1)
    same_p = position_held(p[:-1], p[1:], pos_tol_m) & pair_ok
    same_R = np.abs(np.diff(T[:, :3, :3].reshape(n, 9), axis=0)).max(axis=1) <= rot_tol
    out: list[FaultEvent] = []
    masks = [("hold", same_p)]
    if dead_reckoning and n >= 5:
        masks.append(("imu", smooth_pairs(t, p, pair_ok & ~same_p, smooth_tol_m)))
    for kind, mask in masks:
        for a, b in runs(mask):       # mask[k] compares samples k and k+1: run a..b covers samples a..b
            if b - a + 1 < min_samples or t[b] - t[a] < min_s:
                continue
            k = kind
            if kind == "hold" and same_R[a:b].all():
                k = "frozen"
            t_end = float(t[b + 1]) if b + 1 < n else float(t[b])
            out.append(FaultEvent(k, float(t[a]), t_end, a, b, note=f"{b - a} held samples"))
    out.sort(key=lambda e: e.t_start)
    return out


def sample_index(t: np.ndarray) -> np.ndarray:
    """Sample numbers (n,) float of stream times t (n,) increasing: each gap counts as the whole number of
    nominal intervals (the median one) it spans, at least one, so dropped samples and time-stamp jitter
    do not bend a polynomial of the sample number."""
    dt = np.diff(np.asarray(t, float))
    pos = dt[dt > 0]
    if len(pos) == 0:
        return np.arange(len(t), dtype=float)
    steps = np.maximum(1.0, np.rint(dt / float(np.median(pos))))
    return np.concatenate([[0.0], np.cumsum(steps)])


def smooth_pairs(t: np.ndarray, p: np.ndarray, pair_ok: np.ndarray, smooth_tol_m: float = SMOOTH_TOL_M) -> np.ndarray:
    """Dead reckoning: (n-1,) bool, True for the sample pairs k, k+1 of a stretch whose positions p (n, 3)
    lack the optical jitter. The test is the third divided difference over the sample number
    (`sample_index`, so a dropped sample does not break a stretch) of every 4 samples: for an optical
    solution it is the jitter, for a pose integrated from the IMU the motion's jerk, which is 20x
    smaller even at 30 Hz (the simulator's walks; real hand-held motion at 100 Hz likewise). Smooth
    = below `SMOOTH_REL` of the stream's median (and at least smooth_tol_m), in at least
    `SMOOTH_MIN_WINDOWS` windows in a row (a single small value is chance; three are not).
    pair_ok (n-1,): pairs that may count (both valid, finite, not held)."""
    n = len(p)
    smooth = np.zeros(max(n - 1, 0), bool)
    if n < 4 + SMOOTH_MIN_WINDOWS - 1:
        return smooth
    # over the sample number as stamped, and with gaps counted: a dropped sample bends the first, a
    # gap misread from jittered stamps (1000 Hz) the second; smooth in either counts
    u = sample_index(t)
    d3 = np.minimum(_third_differences(p, np.arange(n, dtype=float)), _third_differences(p, u))
    # a window across a gap of more than a few samples says nothing about the jitter (the TUM slice's
    # 0.4 s gap read as smooth, and the switching bias at its end was no step any more)
    ok = pair_ok[:-2] & pair_ok[1:-1] & pair_ok[2:] & np.isfinite(d3) & (u[3:] - u[:-3] <= SMOOTH_MAX_SPAN)
    if not ok.any():
        return smooth
    median = float(np.median(d3[ok]))
    tol = max(smooth_tol_m, SMOOTH_REL * median)
    for a, b in runs(_bridge_blips(ok & (d3 <= tol), ok & (d3 <= median))):
        smooth[a:b + 2] = True
    return smooth & pair_ok


def _bridge_blips(smooth: np.ndarray, small: np.ndarray) -> np.ndarray:
    """Runs of at least SMOOTH_MIN_WINDOWS smooth (k,) bool windows, with gaps of at most SMOOTH_BLIP
    windows between two such runs filled where every window of the gap is `small` (below the stream's
    median): a time stamp one interval off at 1000 Hz bends the 3-4 windows of its sample by a fraction
    of the jitter (seed 803: a 0.9 s IMU stretch cut there into pieces, its last 55 ms dropped as too
    short and the snap back at its end read as a 49 mm step). A step bends them by more than the
    jitter and is never bridged."""
    out = np.zeros(len(smooth), bool)
    for a, b in runs(smooth):
        if b - a >= SMOOTH_MIN_WINDOWS:     # runs long enough to be dead reckoning on their own
            out[a:b] = True
    for a, b in runs(~out):
        if 0 < a and b < len(out) and b - a <= SMOOTH_BLIP and small[a:b].all():
            out[a:b] = True
    return out


def _third_differences(p: np.ndarray, u: np.ndarray) -> np.ndarray:
    """|6 x third divided difference| (n-3,) of positions p (n, 3) over sample numbers u (n,): window k
    spans samples k..k+3; zero for any quadratic motion, however the samples are spaced."""
    f = np.asarray(p, float)
    for order in (1, 2, 3):
        f = np.diff(f, axis=0) / (u[order:] - u[:-order])[:, None]
    return 6.0 * np.linalg.norm(f, axis=1)


def step_edges(t: np.ndarray, p: np.ndarray, valid: np.ndarray, threshold_m: float, window: int = 12,
               exclude: list[tuple[float, float]] = (), guard_s: float = 0.03):
    """Position steps of a stream: list of (i, step (3,)) with the step between samples i-1 and i,
    measured between straight-line fits of `window` valid samples on either side (so the motion and the
    jitter do not count). Candidates depart from the local motion (median of the neighbouring steps)
    by 0.6 * threshold_m; steps within guard_s of the (t0, t1) intervals of `exclude` (holds, losses)
    are not looked for, and the fit windows stop at them (a hold's samples are not the motion; a step
    just before or after one is looked for all the same, on the samples between); one physical step
    keeps its largest candidate."""
    n = len(t)
    if n < 8:
        return []
    d = np.diff(p, axis=0)
    pair_ok = valid[1:] & valid[:-1] & np.all(np.isfinite(d), axis=1)
    d = np.where(pair_ok[:, None], d, 0.0)
    k = 5
    pad = np.pad(d, ((k, k), (0, 0)), mode="edge")
    win = np.lib.stride_tricks.sliding_window_view(pad, 2 * k + 1, axis=0)
    pred = np.median(np.concatenate([win[..., :k], win[..., k + 1:]], axis=-1), axis=-1)
    cand = np.flatnonzero(pair_ok & (np.linalg.norm(d - pred, axis=1) > 0.6 * threshold_m)) + 1
    lo_from, hi_to = _fit_limits(t, exclude)
    edges: list[tuple[int, np.ndarray]] = []
    for i in cand:
        if any(a - guard_s <= t[i] <= b + guard_s for a, b in exclude):
            continue
        step = _step_at(t, p, valid, i, max(0, i - window, lo_from[i - 1]), min(n, i + window, hi_to[i]),
                        max(3, window // 2))
        if step is None or np.linalg.norm(step) < threshold_m:
            continue
        if edges and i - edges[-1][0] < window:
            prev = edges[-1][1]
            # an excursion shorter than the fit window (a sample marked valid that is wrong, a 20 ms
            # jump, any jump of a 30 Hz stream under 0.4 s) steps out and back inside one window: both
            # edges stay, for pair_jumps (kept as the larger one, it was read as an unreturned step)
            if np.linalg.norm(prev + step) > 0.5 * max(np.linalg.norm(prev), np.linalg.norm(step)):
                if np.linalg.norm(step) > np.linalg.norm(prev):
                    edges[-1] = (i, step)
                continue
        edges.append((i, step))
    return _recheck(t, p, valid, edges, window, threshold_m, lo_from, hi_to)


def _step_at(t, p, valid, i: int, lo_start: int, hi_end: int, min_side: int):
    """Step (3,) between line fits of the valid samples lo_start..i-1 and i..hi_end-1 at the edge
    between samples i-1 and i; None with fewer than min_side samples on a side (a noisy fit)."""
    lo = np.arange(lo_start, i)
    hi = np.arange(i, hi_end)
    lo, hi = lo[valid[lo]], hi[valid[hi]]
    if min(len(lo), len(hi)) < min_side:
        return None
    t_edge = 0.5 * (t[i - 1] + t[i])
    return line_fit_at(t[hi], p[hi], t_edge) - line_fit_at(t[lo], p[lo], t_edge)


def _recheck(t, p, valid, edges, window: int, threshold_m: float, lo_from, hi_to):
    """Each edge measured again with its fit windows stopped at the neighbouring edges: a step in the far
    part of a fit window tilts that side's line, which reads as a step of the opposite sign ahead of it
    (seed 3095: a -7 mm edge 0.16 s before a 9 mm jump's onset, paired with it as a jump, the real return
    then left unpaired). Edges that fall under the threshold go; with fewer than 3 samples between two
    edges (a wrong sample or two marked valid) the first measurement stands."""
    n = len(t)
    out = []
    for k, (i, step) in enumerate(edges):
        lo_start = max(0, i - window, lo_from[i - 1], edges[k - 1][0] if k > 0 else 0)
        hi_end = min(n, i + window, hi_to[i], edges[k + 1][0] if k + 1 < len(edges) else n)
        # between two edges closer than half a window, 3 samples a side still measure it without the
        # neighbour (seed 5082: an edge 4 samples before a 55 mm onset read 8.7 mm, an unreturned step)
        again = _step_at(t, p, valid, i, lo_start, hi_end, 3)
        if again is not None:
            if np.linalg.norm(again) < threshold_m:
                continue
            step = again
        out.append((i, step))
    return out


def _fit_limits(t: np.ndarray, exclude) -> tuple[np.ndarray, np.ndarray]:
    """Per sample i of t (n,): the first index after the last sample inside an excluded (t0, t1)
    interval at or before i, and the first index inside one after i (n if none)."""
    n = len(t)
    blocked = np.zeros(n, bool)
    for a, b in exclude:
        blocked |= (t > a) & (t < b)
    idx = np.arange(n)
    lo_from = np.maximum.accumulate(np.where(blocked, idx, -1)) + 1
    hi_to = np.minimum.accumulate(np.where(blocked, idx, n)[::-1])[::-1]
    return lo_from, hi_to


def line_fit_at(t: np.ndarray, y: np.ndarray, t0: float) -> np.ndarray:
    """Value at t0 of a least-squares straight line through (t (k,), y (k, d))."""
    if len(t) < 2:
        return y.mean(axis=0)
    A = np.stack([np.ones_like(t), t - t0], axis=1)
    coef, *_ = np.linalg.lstsq(A, y, rcond=None)
    return coef[0]


def pair_jumps(t: np.ndarray, edges, max_s: float, pair_tol_m: float):
    """Pair steps into jumps: a step cancelled (within pair_tol_m) by a later one within max_s.
    Returns (jumps [(i_on, i_off)], unpaired [i])."""
    used: set[int] = set()
    jumps, single = [], []
    for a, (i, s1) in enumerate(edges):
        if a in used:
            continue
        partner = None
        for b in range(a + 1, len(edges)):
            j, s2 = edges[b]
            if t[j] - t[i] > max_s:
                break
            if b not in used and np.linalg.norm(s1 + s2) <= pair_tol_m:
                partner = b
                break
        used.add(a)
        if partner is None:
            single.append(i)
        else:
            used.add(partner)
            jumps.append((i, edges[partner][0]))
    return jumps, single


def pair_weak(t: np.ndarray, single: list[int], step_of: dict, weak_edges, max_s: float, rel_tol: float = 0.35):
    """Unreturned steps (indices `single`, steps in step_of) whose other edge measured under the step
    threshold: a jump of 4-6 mm reads one edge at 4.3 mm and the other at 3.8 (seed 4089: the frames
    between were called healthy 4-6 mm off, and the frames after it a new segment). `weak_edges` are
    the edges found at a lower threshold; one of them that is no edge of step_of (every edge found at
    the threshold, paired or not), within max_s (before or after), that cancels the strong one within
    rel_tol of its size pairs with it. So only steps of up to threshold / (1 - rel_tol) (6 mm) are
    reached, and a noise edge that cancels one that closely is unlikely (the 3D cone is a few per cent
    of the directions). Returns (jumps [(i_on, i_off)], still single [i], steps {i: step})."""
    weak = {j: s for j, s in weak_edges if j not in step_of}
    taken: set[int] = set()
    jumps, rest, steps = [], [], {}
    for i in single:
        s1 = step_of[i]
        best = None
        for j, s2 in weak.items():
            if j in taken or abs(t[j] - t[i]) > max_s:
                continue
            err = float(np.linalg.norm(s1 + s2))
            if err <= rel_tol * float(np.linalg.norm(s1)) and (best is None or err < best[1]):
                best = (j, err)
        if best is None:
            rest.append(i)
            continue
        j = best[0]
        taken.add(j)
        steps[j] = weak[j]
        jumps.append((min(i, j), max(i, j)))
    return jumps, rest, steps
