"""Tracker priors and fault flags: every frame gets a camera pose from the tracker and flags.

Faults found in the raw tracker stream (pose of the tracker in the tracking frame):
- invalid: no valid sample close enough to the frame time;
- frozen: the same pose repeated (jitter-free) for a stretch, i.e. the tracker held its last pose;
- jump: a step in position that returns within `jump_max_s` (a transient offset). The offset is
  measured from the two edges (constant-velocity fits on both sides) and removed from the stretch;
  the frames stay flagged so registration can check them;
- switching bias: after a loss of tracking (an invalid stretch) or an unreturned step, the tracking
  frame itself may have moved. Frames get a `segment` number that increases at each such event;
  registration estimates one rigid correction per segment.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from scanmap import geometry
from scanmap.config import PosesConfig
from scanmap.session import PoseStream

FLAG_NAMES = ("invalid", "frozen", "jump", "after_loss")


@dataclass
class FaultEvent:
    kind: str            # "frozen", "jump", "loss", "step"
    t_start: float
    t_end: float
    magnitude_m: float = 0.0

    def to_dict(self) -> dict:
        return {"kind": self.kind, "t_start": self.t_start, "t_end": self.t_end, "magnitude_m": self.magnitude_m}


@dataclass
class PriorPoses:
    """Per frame: t (m,), T_world_camera (m, 4, 4) prior (jump offsets removed), flags {name: (m,) bool},
    segment (m,) int (0 = before any loss of tracking), events (stream-level faults)."""

    t: np.ndarray
    T_world_camera: np.ndarray
    flags: dict[str, np.ndarray]
    segment: np.ndarray
    events: list[FaultEvent] = field(default_factory=list)

    @property
    def healthy(self) -> np.ndarray:
        """Frames whose prior is trusted as is."""
        return ~(self.flags["invalid"] | self.flags["frozen"] | self.flags["jump"])

    def flag_names(self, i: int) -> list[str]:
        return [k for k, v in self.flags.items() if v[i]]


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Runs of True as (start, end_exclusive) index pairs."""
    m = np.concatenate([[False], np.asarray(mask, bool), [False]])
    d = np.diff(m.astype(np.int8))
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)))


def frozen_intervals(stream: PoseStream, cfg: PosesConfig) -> list[tuple[float, float]]:
    """Times (t_first, t_last) of stretches where valid samples repeat the same pose."""
    v = np.flatnonzero(stream.valid)
    if len(v) < 3:
        return []
    p = stream.positions[v]
    R = stream.T_tracking_tracker[v, :3, :3]
    same = (np.linalg.norm(np.diff(p, axis=0), axis=1) <= cfg.frozen_tol_m) & \
           (np.abs(np.diff(R.reshape(len(v), 9), axis=0)).max(axis=1) <= 1e-9)
    out = []
    t = stream.t[v]
    for a, b in _runs(same):  # same[k] compares sample k and k+1: run a..b covers samples a..b
        if b - a >= 2 and t[b] - t[a] >= cfg.frozen_min_s:
            out.append((float(t[a]), float(t[b])))
    return out


def _line_fit_at(t: np.ndarray, p: np.ndarray, t0: float) -> np.ndarray:
    """Position at t0 of a least-squares line through (t, p (k, 3))."""
    if len(t) < 2:
        return p.mean(axis=0)
    A = np.stack([np.ones_like(t), t - t0], axis=1)
    coef, *_ = np.linalg.lstsq(A, p, rcond=None)
    return coef[0]


def _step_edges(stream: PoseStream, cfg: PosesConfig, exclude: list[tuple[float, float]]):
    """Position steps in the stream: list of (sample index i (step between i-1 and i), step (3,))."""
    n = len(stream)
    if n < 8:
        return []
    t, p, valid = stream.t, stream.positions, stream.valid
    Rt = stream.T_tracking_tracker[:, :3, :3]
    pair_ok = valid[1:] & valid[:-1]
    d = np.diff(p, axis=0)
    # predicted step from the local velocity (median of the neighbouring steps)
    k = 5
    pad = np.pad(d, ((k, k), (0, 0)), mode="edge")
    windows = np.lib.stride_tricks.sliding_window_view(pad, 2 * k + 1, axis=0)  # (n-1, 3, 2k+1)
    windows = np.concatenate([windows[..., :k], windows[..., k + 1:]], axis=-1)
    pred = np.median(windows, axis=-1)
    resid = np.linalg.norm(d - pred, axis=1)
    cand = np.flatnonzero(pair_ok & (resid > 0.6 * cfg.jump_step_m)) + 1
    edges = []
    w = 12
    for i in cand:
        ti = t[i]
        # the fit windows reach w samples to each side: keep them off excluded stretches
        margin = max(cfg.guard_s, 1.5 * w * float(np.median(np.diff(t))))
        if any(a - margin <= ti <= b + margin for a, b in exclude):
            continue
        lo = np.arange(max(0, i - w), i)
        hi = np.arange(i, min(n, i + w))
        lo, hi = lo[valid[lo]], hi[valid[hi]]
        if len(lo) < 3 or len(hi) < 3:
            continue
        t_edge = 0.5 * (t[i - 1] + t[i])
        step = _line_fit_at(t[hi], p[hi], t_edge) - _line_fit_at(t[lo], p[lo], t_edge)
        if np.linalg.norm(step) >= cfg.jump_step_m:
            # rotation step: rotation vectors relative to the sample before the edge, fitted linearly
            # in time on both sides (hand-held cameras turn ~0.1 deg per 4 ms sample)
            R0 = Rt[i - 1]
            rv = Rotation.from_matrix(Rt[np.concatenate([lo, hi])] @ R0.T).as_rotvec()
            rstep = _line_fit_at(t[hi], rv[len(lo):], t_edge) - _line_fit_at(t[lo], rv[:len(lo)], t_edge)
            edges.append((i, step, rstep))
    # one physical step is seen by every candidate whose fit windows straddle it: keep the largest
    kept: list = []
    for e in edges:
        if kept and e[0] - kept[-1][0] < w:
            if np.linalg.norm(e[1]) > np.linalg.norm(kept[-1][1]):
                kept[-1] = e
            continue
        kept.append(e)
    edges = kept
    return edges


def analyse_stream(stream: PoseStream, cfg: PosesConfig):
    """Faults of the raw stream. Returns (corrected stream, events, frozen, jumps, boundaries) where
    jumps are (t_start, t_end) with their offsets removed from the corrected stream and boundaries are
    the times at which a new segment starts (after a loss of tracking or an unreturned step)."""
    events: list[FaultEvent] = []
    frozen = frozen_intervals(stream, cfg)
    events += [FaultEvent("frozen", a, b) for a, b in frozen]
    # losses of tracking: runs of invalid samples (inside the stream)
    losses = []
    for a, b in _runs(~stream.valid):
        if a == 0 or b >= len(stream):
            continue
        losses.append((float(stream.t[a - 1]), float(stream.t[b])))
    events += [FaultEvent("loss", a, b) for a, b in losses]
    # a frozen stretch ends with a step to the true pose; a loss ends with a possible bias: not jumps
    exclude = [(a, b) for a, b in frozen] + losses
    edges = _step_edges(stream, cfg, exclude)
    T = stream.T_tracking_tracker.copy()
    jumps: list[tuple[float, float]] = []
    boundaries = [b for _, b in losses]
    used = set()
    for ei, (i, s1, r1) in enumerate(edges):
        if ei in used:
            continue
        partner = None
        for ej in range(ei + 1, len(edges)):
            j, s2, _ = edges[ej]
            if stream.t[j] - stream.t[i] > cfg.jump_max_s:
                break
            if np.linalg.norm(s1 + s2) <= cfg.jump_pair_tol_m:
                partner = ej
                break
        if partner is None:
            boundaries.append(float(stream.t[i]))
            events.append(FaultEvent("step", float(stream.t[i - 1]), float(stream.t[i]), float(np.linalg.norm(s1))))
            used.add(ei)
            continue
        j, s2, r2 = edges[partner]
        used.update((ei, partner))
        offset = 0.5 * (s1 - s2)
        R_off = Rotation.from_rotvec(0.5 * (r1 - r2)).as_matrix()
        T[i:j, :3, 3] -= offset
        T[i:j, :3, :3] = R_off.T @ T[i:j, :3, :3]
        jumps.append((float(stream.t[i - 1]), float(stream.t[j])))
        events.append(FaultEvent("jump", float(stream.t[i - 1]), float(stream.t[j]), float(np.linalg.norm(offset))))
    corrected = PoseStream(stream.t, T, stream.valid)
    return corrected, events, frozen, jumps, sorted(boundaries)


def _in_intervals(t: np.ndarray, intervals, guard: float) -> np.ndarray:
    out = np.zeros(len(t), bool)
    for a, b in intervals:
        out |= (t >= a - guard) & (t <= b + guard)
    return out


def prior_poses(session, cfg: PosesConfig) -> PriorPoses:
    """Prior camera poses and fault flags for every frame record of `session`."""
    stream = session.poses
    t = np.array([f.t for f in session.frames], dtype=float)
    corrected, events, frozen, jumps, boundaries = analyse_stream(stream, cfg)
    T_tracker, valid = corrected.at(t, max_gap=cfg.max_pose_gap_s)
    T_world_camera = T_tracker @ session.T_tracker_camera
    finite = np.all(np.isfinite(T_world_camera.reshape(len(t), -1)), axis=1)
    T_world_camera[~finite] = np.eye(4)
    flags = {
        "invalid": ~valid | ~finite,
        "frozen": _in_intervals(t, frozen, cfg.guard_s),
        "jump": _in_intervals(t, jumps, cfg.guard_s),
        "after_loss": np.zeros(len(t), bool),
    }
    segment = np.searchsorted(np.asarray(boundaries, float), t, side="right") if boundaries else np.zeros(len(t), int)
    flags["after_loss"] = segment > 0
    return PriorPoses(t, T_world_camera, flags, segment.astype(int), events)


def camera_motion(T_world_camera: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Frame-to-frame translation (m-1,) metres and rotation (m-1,) radians."""
    return geometry.pose_error(T_world_camera[:-1], T_world_camera[1:])
