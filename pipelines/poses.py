"""Tracker priors and fault hints: every frame gets a camera pose from the tracker and flags.

The stream faults are those of scanmap.faults (one vocabulary with the tracker diagnostics and the
recorder's monitor). They are hints, not verdicts: pipelines.registration checks every frame against
the depth of trusted frames and decides. Here:
- invalid: no valid sample close enough to the frame time;
- frozen: a hold of the position (the orientation repeating or still moving on the gyro) or a
  dead-reckoned stretch (position without optical jitter);
- jump: a step in position that returns within `jump_max_s` (a transient offset). The offset is
  measured from the two edges (straight-line fits on both sides) and removed from the stretch; the
  frames stay flagged so registration checks them;
- after_loss / segment: after a loss of tracking or an unreturned step the tracking frame itself may
  have moved (a switching bias). Frames get a `segment` number that increases at each such event;
  registration confirms a bias with the depth before it corrects the frames of a segment.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from scanmap import geometry
from scanmap.config import PosesConfig
from scanmap.faults import FaultEvent, find_holds, find_losses, line_fit_at, pair_jumps, pair_weak, step_edges
from scanmap.session import PoseStream

FLAG_NAMES = ("invalid", "frozen", "jump", "after_loss")


@dataclass
class PriorPoses:
    """Per frame: t (m,), T_world_camera (m, 4, 4) prior (jump offsets removed), flags {name: (m,) bool},
    segment (m,) int (0 = before any loss of tracking), events (stream-level faults), time_offset_s
    (a frame stamped t was posed at tracker time t + time_offset_s)."""

    t: np.ndarray
    T_world_camera: np.ndarray
    flags: dict[str, np.ndarray]
    segment: np.ndarray
    events: list[FaultEvent] = field(default_factory=list)
    time_offset_s: float = 0.0
    segment_causes: dict[int, str] = field(default_factory=dict)  # segment -> what began it: "loss" | "step"
    referenced: bool = False        # the poses are relative to a static reference tracker (pipelines.reference)

    def segment_cause(self, s: int) -> str:
        """What began segment s: "start" (the first frames), "loss" (a loss of tracking) or "step" (an
        unreturned step of the camera's tracker)."""
        return "start" if s == 0 else self.segment_causes.get(int(s), "loss")

    @property
    def healthy(self) -> np.ndarray:
        """Frames the stream gives no reason to doubt."""
        return ~(self.flags["invalid"] | self.flags["frozen"] | self.flags["jump"])

    def flag_names(self, i: int) -> list[str]:
        return [k for k, v in self.flags.items() if v[i]]


def frozen_intervals(stream: PoseStream, cfg: PosesConfig) -> list[tuple[float, float]]:
    """Times (t_first, t_next_live) of holds (scanmap.faults.find_holds) of the stream."""
    return [(e.t_start, e.t_end) for e in _holds(stream, cfg)]


def _holds(stream: PoseStream, cfg: PosesConfig) -> list[FaultEvent]:
    return find_holds(stream.t, stream.T_tracking_tracker, stream.valid, min_s=cfg.frozen_min_s,
                      pos_tol_m=cfg.frozen_tol_m)


def _rotation_step(Rt: np.ndarray, t: np.ndarray, valid: np.ndarray, i: int, w: int) -> np.ndarray:
    """Rotation vector of the step between samples i-1 and i, from straight-line fits of the rotation
    vectors (relative to sample i-1) on both sides."""
    n = len(t)
    lo = np.arange(max(0, i - w), i)
    hi = np.arange(i, min(n, i + w))
    lo, hi = lo[valid[lo]], hi[valid[hi]]
    t_edge = 0.5 * (t[i - 1] + t[i])
    rv = Rotation.from_matrix(Rt[np.concatenate([lo, hi])] @ Rt[i - 1].T).as_rotvec()
    return line_fit_at(t[hi], rv[len(lo):], t_edge) - line_fit_at(t[lo], rv[:len(lo)], t_edge)


def analyse_stream(stream: PoseStream, cfg: PosesConfig, referenced: bool = False):
    """Fault hints of the raw stream. Returns (corrected stream, events, holds, jumps, boundaries) where
    holds and jumps are (t_start, t_end) intervals, jumps have their offsets removed from the corrected
    stream and boundaries are the times at which a new segment may start (after a loss of tracking or
    an unreturned step). referenced: the stream is relative to a static reference tracker
    (pipelines.reference), so an unreturned step is the camera tracker's own error (_own_steps)."""
    holds = _holds(stream, cfg)
    losses = find_losses(stream.t, stream.valid)
    events: list[FaultEvent] = holds + losses
    # a hold ends with a step to the true pose; a loss ends with a possible bias: not jumps
    exclude = [(e.t_start, e.t_end) for e in holds + losses]
    w = 12
    edges = step_edges(stream.t, stream.positions, stream.valid, cfg.jump_step_m, w, exclude, cfg.guard_s)
    pairs, single = pair_jumps(stream.t, edges, cfg.jump_max_s, cfg.jump_pair_tol_m)
    step_of = dict(edges)
    if single:      # a jump near the threshold: its other edge may measure just under it
        weak = step_edges(stream.t, stream.positions, stream.valid, 0.6 * cfg.jump_step_m, w, exclude, cfg.guard_s)
        more, single, weak_steps = pair_weak(stream.t, single, step_of, weak, cfg.jump_max_s)
        pairs = sorted(pairs + more)
        step_of.update(weak_steps)
    T = stream.T_tracking_tracker.copy()
    Rt = stream.T_tracking_tracker[:, :3, :3]
    t = stream.t
    jumps: list[tuple[float, float]] = []
    boundaries = [e.t_end for e in losses]
    for i in single:
        if not referenced:
            boundaries.append(float(t[i]))
        events.append(FaultEvent("step", float(t[i - 1]), float(t[i]), i - 1, i,
                                 float(1000 * np.linalg.norm(step_of[i])),
                                 note="the camera tracker's own: offset removed" if referenced else ""))
    if referenced:
        jumps += _own_steps(T, stream, single, step_of, losses, w)
    for i, j in pairs:
        offset = 0.5 * (step_of[i] - step_of[j])
        rv = 0.5 * (_rotation_step(Rt, t, stream.valid, i, w) - _rotation_step(Rt, t, stream.valid, j, w))
        R_off = Rotation.from_rotvec(rv).as_matrix()
        T[i:j, :3, 3] -= offset
        T[i:j, :3, :3] = R_off.T @ T[i:j, :3, :3]
        jumps.append((float(t[i - 1]), float(t[j])))
        events.append(FaultEvent("jump", float(t[i - 1]), float(t[j]), i - 1, j,
                                 float(1000 * np.linalg.norm(offset)), float(np.degrees(np.linalg.norm(rv)))))
    events.sort(key=lambda e: e.t_start)
    corrected = PoseStream(stream.t, T, stream.valid)
    return corrected, events, [(e.t_start, e.t_end) for e in holds], jumps, sorted(boundaries)


def _own_steps(T: np.ndarray, stream: PoseStream, single: list[int], step_of: dict, losses: list[FaultEvent],
               w: int) -> list[tuple[float, float]]:
    """Remove (in place, from T (n, 4, 4)) the offsets of unreturned steps of a stream relative to a
    static reference, and return their (t_start, t_end) intervals. The reference took every change of
    tracking frame out (a re-solve moves both trackers alike), so a step the relative stream still shows
    is the camera tracker's own error, a jump that did not return within jump_max_s: its offset is
    measured at its edge (as a jump's) and removed up to the next loss, whose re-solve ends it, or to the
    end; later steps add theirs (a long jump's return cancels its onset). Its frames are flagged "jump"
    for registration to check, in the map frame's segment: a segment of its own asked registration to
    confirm a correction from the depth (seed 672: a 43 mm step of 3 s, corrected with errors growing to
    5.6 mm, where the edge measures it within a millimetre)."""
    t, n = stream.t, len(stream)
    Rt = stream.T_tracking_tracker[:, :3, :3]
    loss_starts = np.array(sorted(e.i_start for e in losses), int)
    out = []
    for i in single:
        later = loss_starts[loss_starts > i]
        j = int(later[0]) if len(later) else n
        R_off = Rotation.from_rotvec(_rotation_step(Rt, t, stream.valid, i, w)).as_matrix()
        T[i:j, :3, 3] -= step_of[i]
        T[i:j, :3, :3] = R_off.T @ T[i:j, :3, :3]
        out.append((float(t[i - 1]), float(t[min(j, n - 1)])))
    return out


def _in_intervals(t: np.ndarray, intervals, guard: float) -> np.ndarray:
    out = np.zeros(len(t), bool)
    for a, b in intervals:
        out |= (t >= a - guard) & (t <= b + guard)
    return out


def prior_poses(session, cfg: PosesConfig, time_offset_s: float = 0.0) -> PriorPoses:
    """Prior camera poses and fault hints for every frame record of `session`, the tracker sampled at
    frame time + time_offset_s (the frames keep their own time stamps)."""
    stream = session.poses
    t = np.array([f.t for f in session.frames], dtype=float)
    if len(stream) == 0:
        T = np.tile(np.eye(4), (len(t), 1, 1))
        flags = {k: np.zeros(len(t), bool) for k in FLAG_NAMES}
        flags["invalid"][:] = True
        return PriorPoses(t, T, flags, np.zeros(len(t), int), [], time_offset_s)
    referenced = getattr(session, "T_map_reference", None) is not None
    corrected, events, frozen, jumps, boundaries = analyse_stream(stream, cfg, referenced)
    ts = t + time_offset_s
    T_tracker, valid = corrected.at(ts, max_gap=cfg.max_pose_gap_s)
    T_world_camera = T_tracker @ session.T_tracker_camera
    finite = np.all(np.isfinite(T_world_camera.reshape(len(t), -1)), axis=1)
    T_world_camera[~finite] = np.eye(4)
    # a frame at an unreturned step's edge is posed between the two frames: as suspect as a jump's
    step_edges_s = [(e.t_start, e.t_end) for e in events if e.kind == "step"]
    flags = {
        "invalid": ~valid | ~finite,
        "frozen": _in_intervals(ts, frozen, cfg.guard_s),
        "jump": _in_intervals(ts, jumps + step_edges_s, cfg.guard_s),
    }
    loss_ends = {e.t_end for e in events if e.kind == "loss"}
    segment, causes = _segments(ts, boundaries, loss_ends, referenced)
    flags["after_loss"] = segment > 0
    return PriorPoses(t, T_world_camera, flags, segment, events, time_offset_s, causes, referenced)


def _segments(ts: np.ndarray, boundaries: list[float], loss_ends: set, referenced: bool):
    """Segment (m,) int of frames at tracker times ts (m,) and what began each segment ("loss" | "step").
    A loss or a step before the first frame divides nothing this session maps: the first frame's
    tracking frame is the map frame (segment 0). With the poses relative to a static reference
    (`referenced`), a loss ends in the map frame: the reference took the re-solve's change of frame
    out, and a re-solve also ends the camera tracker's own unreturned step (a mis-solve of that tracker),
    so the frames after it are segment 0 again (seed 672 with the reference: its 14 frames after a loss
    were a segment registration could not confirm, none kept, although they were within 0.8 mm)."""
    b = np.asarray(boundaries, float)
    segment = np.searchsorted(b, ts, side="right") if len(b) else np.zeros(len(ts), int)
    first = int(segment.min()) if len(segment) else 0
    segment = segment - first
    causes = {k - first: ("loss" if x in loss_ends else "step") for k, x in enumerate(boundaries, start=1) if k > first}
    if referenced:      # a step of the camera's own after the loss still begins a segment of its own
        for k in sorted(causes):
            if causes[k] == "loss":
                segment[segment == k] = 0
                del causes[k]
    return segment.astype(int), causes


def camera_motion(T_world_camera: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Frame-to-frame translation (m-1,) metres and rotation (m-1,) radians."""
    return geometry.pose_error(T_world_camera[:-1], T_world_camera[1:])
