"""A static reference tracker fixed in the simulated cell (``scanmap simulate --reference``, issue 20).

It stands on a post near a corner of the fence and sees the same base stations as the camera's
tracker: at every loss of the camera's tracking the base stations are re-solved, and the reference
moves by the same change of tracking frame (the switching bias B of devices.simulator.tracker:
``T_tracking_reference = B @ T_world_reference``). Besides it has its own faults: jitter (0.1-0.8 mm),
occasional returning jumps (3-30 mm, a reflection or a briefly mis-solved pose), an occlusion of its
own now and then, and during some of the camera's losses it loses tracking too. As bad input it can
be pushed (``reference_moves_mm``): a slide of that many mm over 0.3-3 s, after which it stays put.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from scanmap import geometry
from scanmap.session import POSES_HEADER, format_pose_rows

from devices.simulator.tracker import FaultEvent, TrackerFaults, frame_biases
from devices.simulator.truth import dumps_compact

TRUTH_FILE = "reference.json"
TRUTH_POSES = "reference_poses.csv"


@dataclass
class ReferenceRig:
    """The reference tracker of one simulated world."""
    serial: str
    T_world_reference: np.ndarray          # (4, 4) where it stands (before any push)
    events: list[FaultEvent]               # its own faults (jumps, its losses: no bias of their own)
    jitter_mm: float
    faults: TrackerFaults
    push: dict | None = None               # {"t_start", "t_end", "offset_m": (3,)}: the bad-input slide
    camera_losses: list = field(default_factory=list)   # the re-solves it shares (the camera's loss events)

    def true_poses(self, t: np.ndarray) -> np.ndarray:
        """True T_world_reference (n, 4, 4) at times t (n,)."""
        t = np.asarray(t, float)
        T = np.tile(self.T_world_reference, (len(t), 1, 1))
        if self.push is not None:
            a, b = self.push["t_start"], self.push["t_end"]
            s = np.clip((t - a) / max(b - a, 1e-9), 0.0, 1.0)
            s = s * s * (3 - 2 * s)                  # a smooth push: accelerates, then stops
            T[:, :3, 3] += s[:, None] * np.asarray(self.push["offset_m"])
        return T


def reference_pose(seed: int, half_extent) -> np.ndarray:
    """T_world_reference: on a post 1.0-2.0 m high, 0.2-0.4 m inside a corner of the fence, turned at random."""
    rng = np.random.default_rng([seed, 2020])
    corner = np.array([rng.choice([-1, 1]), rng.choice([-1, 1])])
    xy = corner * (np.asarray(half_extent, float) - rng.uniform(0.2, 0.4, 2))
    R = Rotation.random(random_state=np.random.default_rng([seed, 2021]).integers(1 << 31)).as_matrix()
    return geometry.make_T(R, [xy[0], xy[1], rng.uniform(1.0, 2.0)])


def _own_events(rng, t0: float, t1: float, camera_losses: list[FaultEvent]) -> list[FaultEvent]:
    """The reference's own faults: returning jumps (one per ~20 s, at least one in half the recordings),
    an occlusion of its own in half the recordings, and its own loss during half the camera's losses."""
    dur = t1 - t0
    events: list[FaultEvent] = []
    for e in camera_losses:
        if rng.uniform() < 0.5:
            a = rng.uniform(e.t_start, e.t_end)
            events.append(FaultEvent("loss", a, min(e.t_end + rng.uniform(0.0, 0.5), t1)))
    n_jumps = int(rng.poisson(dur / 20.0)) + int(rng.uniform() < 0.5)
    busy = [(e.t_start - 0.5, e.t_end + 0.5) for e in camera_losses + events]
    for kind in ["jump"] * n_jumps + (["loss"] if rng.uniform() < 0.5 else []):
        for _ in range(100):
            L = float(np.exp(rng.uniform(np.log(0.02), np.log(3.0)))) if kind == "jump" else rng.uniform(0.2, 1.0)
            lo, hi = t0 + 0.1 * dur, t1 - 0.1 * dur - L
            if hi <= lo:
                continue        # a short recording: no room for this one
            a = rng.uniform(lo, hi)
            if all(a + L + 0.5 < s or a > e_ + 0.5 for s, e_ in busy):
                break
        else:
            continue
        busy.append((a, a + L))
        if kind == "loss":
            events.append(FaultEvent("loss", a, a + L))
            continue
        mm, deg = rng.uniform(3, 30), rng.uniform(0.0, 0.3)
        v = rng.normal(size=3)
        w = rng.normal(size=3)
        T = geometry.make_T(Rotation.from_rotvec(w / np.linalg.norm(w) * np.deg2rad(deg)).as_matrix(),
                            v / np.linalg.norm(v) * mm / 1000)
        events.append(FaultEvent("jump", a, a + L, mm, deg, T.tolist()))
    return sorted(events, key=lambda e: e.t_start)


def make_reference(seed: int, half_extent, camera_events: list[FaultEvent], t0: float, t1: float,
                   timing: dict, moves_mm: float = 0.0, fault_seed: int | None = None) -> ReferenceRig:
    """The reference of simulated world `seed` over the tracker stream [t0, t1]; it shares the camera's
    re-solves (its loss events) and the receiver's timing (rate, stamp jitter, dropped samples). Its
    own faults and jitter are drawn from fault_seed (default: seed)."""
    fault_seed = seed if fault_seed is None else int(fault_seed)
    rng = np.random.default_rng([fault_seed, 2022])
    losses = [e for e in camera_events if e.type == "loss"]
    events = _own_events(rng, t0, t1, losses)
    jitter = float(rng.uniform(0.1, 0.8))
    faults = TrackerFaults(events, jitter_mm=jitter, seed=fault_seed + 20_000, rate_hz=timing["rate_hz"],
                           stamp_jitter_s=timing["stamp_jitter_s"], drop_share=timing["drop_share"])
    push = None
    if moves_mm > 0:
        # bumped while it tracks (a push hidden in a loss that ends with a re-solve looks like the re-solve
        # itself: only the depth can tell, pipelines.registration checks every segment)
        busy = [(e.t_start - 0.5, e.t_end + 0.5) for e in losses + events if e.type == "loss"]
        for _ in range(200):
            a, L = float(rng.uniform(t0 + 0.2 * (t1 - t0), t0 + 0.7 * (t1 - t0))), float(rng.uniform(0.3, 3.0))
            if all(a + L < s or a > e for s, e in busy):
                break
        v = rng.normal(size=3)
        push = {"t_start": a, "t_end": a + L, "offset_m": (v / np.linalg.norm(v) * moves_mm / 1000).tolist()}
    return ReferenceRig(f"sim-reference-{seed}", reference_pose(seed, half_extent), events, jitter, faults, push,
                        losses)


def reference_stream(ref: ReferenceRig, t: np.ndarray, T_tracking_world: np.ndarray | None = None
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The reference's stream as the host records it for true times t (n,): (stamps (k,),
    T_tracking_reference (k, 4, 4), valid (k,)) with its own faults, then the shared change of frame
    (and the recording's tracking frame T_tracking_world, if given)."""
    T, valid = ref.faults.apply(t, ref.true_poses(t))
    T = frame_biases(ref.camera_losses, t) @ T
    if T_tracking_world is not None:
        T = T_tracking_world @ T
    ts, keep = ref.faults.stamps(t)
    return ts[keep], T[keep], valid[keep]


def write_reference(writer, ref: ReferenceRig, t: np.ndarray, T_tracking_world: np.ndarray | None = None) -> None:
    """Record the whole reference stream into the session being written (poses_reference.csv)."""
    ts, T, valid = reference_stream(ref, t, T_tracking_world)
    writer.add_reference_poses(ts, T, valid, serial=ref.serial)


def write_reference_truth(truth: Path, ref: ReferenceRig, t: np.ndarray) -> dict:
    """truth/reference.json and truth/reference_poses.csv (the true stream); returns the truth.json entries."""
    (truth / TRUTH_POSES).write_text(POSES_HEADER + "\n" + format_pose_rows(t, ref.true_poses(t), np.ones(len(t), bool)))
    (truth / TRUTH_FILE).write_text(dumps_compact({
        "serial": ref.serial, "T_world_reference": ref.T_world_reference.tolist(), "jitter_mm": ref.jitter_mm,
        "push": ref.push, "events": [e.to_dict() for e in ref.events],
        "shares": "the switching bias of every loss event of faults.json"}))
    return {"reference": TRUTH_FILE, "reference_poses": TRUTH_POSES}

