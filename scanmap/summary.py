"""A quick health summary of a session: what ``scanmap info`` prints.

The fault scan here is deliberately simple (it reads the raw stream, no camera data): invalid
stretches, frozen stretches (the same pose repeated while marked valid) and single-sample jumps.
The reconstruction's pose stage does the thorough job with the depth data as a second witness.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from scanmap.session import PoseStream, Session

FROZEN_MIN_S = 0.1        # identical valid poses for this long are a frozen tracker, not a still hand
FROZEN_EPS_M = 1e-7       # real trackers jitter by 0.1 mm; a repeat below this is a copy
JUMP_MIN_M = 0.005        # a step this large between consecutive samples, against a smooth neighbourhood


@dataclass
class StreamEvent:
    kind: str       # "invalid", "frozen", "jump"
    t_start: float
    t_end: float
    magnitude: float = 0.0  # metres for a jump

    def describe(self) -> str:
        extra = f", {self.magnitude * 1000:.1f} mm" if self.kind == "jump" else ""
        return f"{self.kind} {self.t_start:.2f}-{self.t_end:.2f} s{extra}"


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Start and end (inclusive) indices of runs of True in ``mask (n,)``."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1) - 1))


def scan_stream(stream: PoseStream) -> list[StreamEvent]:
    """Invalid stretches, frozen stretches and jumps in a raw pose stream, in time order."""
    events: list[StreamEvent] = []
    if len(stream) < 3:
        return events
    t, p, valid = stream.t, stream.positions, stream.valid
    for a, b in _runs(~valid):
        events.append(StreamEvent("invalid", t[a], t[b]))
    step = np.linalg.norm(np.diff(p, axis=0), axis=1)
    rot_same = np.all(np.abs(np.diff(stream.T_tracking_tracker[:, :3, :3].reshape(len(t), 9), axis=0)) < 1e-9, axis=1)
    same = (step < FROZEN_EPS_M) & rot_same & valid[1:] & valid[:-1]
    for a, b in _runs(same):
        if t[b + 1] - t[a] >= FROZEN_MIN_S:
            events.append(StreamEvent("frozen", t[a], t[b + 1]))
    ok = valid[1:] & valid[:-1]
    if ok.sum() > 10:
        # a jump is a step far larger than the typical step around it
        typical = np.median(step[ok])
        for i in np.flatnonzero(ok & (step > max(JUMP_MIN_M, 20 * typical))):
            events.append(StreamEvent("jump", t[i], t[i + 1], float(step[i])))
    return sorted(events, key=lambda e: e.t_start)


@dataclass
class SessionSummary:
    path: str
    kind: str
    frames: int
    duration_s: float
    frame_rate_hz: float
    poses: int
    tracker_rate_hz: float
    valid_share: float
    frames_with_pose: int
    camera: dict
    events: list[StreamEvent] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    def lines(self) -> list[str]:
        c = self.camera
        out = [
            f"session      {self.path} ({self.kind})",
            f"camera       {c['width']}x{c['height']} fx={c['fx']:.1f} fy={c['fy']:.1f} depth={c['depth']}",
            f"frames       {self.frames} over {self.duration_s:.1f} s ({self.frame_rate_hz:.2f} Hz), {self.frames_with_pose} with a tracker pose",
            f"tracker      {self.poses} samples ({self.tracker_rate_hz:.1f} Hz), {100 * self.valid_share:.1f} % valid",
        ]
        counts = {k: sum(e.kind == k for e in self.events) for k in ("invalid", "frozen", "jump")}
        out.append("faults       " + (", ".join(f"{v} {k}" for k, v in counts.items() if v) or "none detected"))
        out += [f"  {e.describe()}" for e in self.events[:20]]
        if len(self.events) > 20:
            out.append(f"  ... {len(self.events) - 20} more")
        return out

    def to_dict(self) -> dict:
        d = dict(self.__dict__)
        d["events"] = [e.__dict__ for e in self.events]
        return d


def _rate(t: np.ndarray) -> float:
    return float((len(t) - 1) / (t[-1] - t[0])) if len(t) > 1 and t[-1] > t[0] else 0.0


def summarize(session: Session) -> SessionSummary:
    t = np.array([f.t for f in session.frames])
    _, _, pose_ok = session.camera_poses_prior()
    ps = session.poses
    return SessionSummary(
        path=str(session.path), kind=session.kind, frames=len(t),
        duration_s=float(t[-1] - t[0]) if len(t) else 0.0, frame_rate_hz=_rate(t),
        poses=len(ps), tracker_rate_hz=_rate(ps.t), valid_share=float(ps.valid.mean()) if len(ps) else 0.0,
        frames_with_pose=int(pose_ok.sum()), camera=session.camera.to_dict(),
        events=scan_stream(ps), warnings=list(session.warnings),
    )
