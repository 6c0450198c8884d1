"""A quick health summary of a session: what ``scanmap info`` prints.

The tracker faults in it are found by the caller (the CLI uses the reconstruction's own detector,
``pipelines.poses.analyse_stream``), so that ``info`` and ``reconstruct`` never disagree about them.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from scanmap.session import Session


@dataclass
class StreamEvent:
    kind: str       # e.g. "loss", "frozen", "jump", "step" (an unreturned step: a switching bias)
    t_start: float
    t_end: float
    magnitude: float = 0.0  # metres, for jumps and steps

    def describe(self) -> str:
        extra = f", {self.magnitude * 1000:.1f} mm" if self.magnitude else ""
        return f"{self.kind} {self.t_start:.2f}-{self.t_end:.2f} s{extra}"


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
        counts: dict[str, int] = {}
        for e in self.events:
            counts[e.kind] = counts.get(e.kind, 0) + 1
        out.append("faults       " + (", ".join(f"{v} {k}" for k, v in counts.items()) or "none detected"))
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


def summarize(session: Session, events: list[StreamEvent] | None = None) -> SessionSummary:
    """Frame and tracker statistics of ``session``, with the tracker ``events`` the caller found."""
    t = np.array([f.t for f in session.frames])
    _, _, pose_ok = session.camera_poses_prior()
    ps = session.poses
    return SessionSummary(
        path=str(session.path), kind=session.kind, frames=len(t),
        duration_s=float(t[-1] - t[0]) if len(t) else 0.0, frame_rate_hz=_rate(t),
        poses=len(ps), tracker_rate_hz=_rate(ps.t), valid_share=float(ps.valid.mean()) if len(ps) else 0.0,
        frames_with_pose=int(pose_ok.sum()), camera=session.camera.to_dict(),
        events=sorted(events or [], key=lambda e: e.t_start), warnings=list(session.warnings),
    )
