"""A simulated live tracker: a smooth hand-held path at ``rate_hz`` with Lighthouse faults, paced in
real time on the host clock.

The fault model is the simulator's (``devices.simulator.tracker``: jitter, jumps, frozen poses,
loss with a switching bias) when that module is present; otherwise a small local model with the same
fault kinds (:class:`_LocalFaults`) is used, so live recording works on either build.
"""
from __future__ import annotations

import time
from typing import Iterator

import numpy as np
from scipy.spatial.transform import Rotation

from devices.trackers.base import PoseSample, PoseSource


def true_path(t: np.ndarray) -> np.ndarray:
    """T_world_tracker (n, 4, 4) of a person walking slowly around a cell (about 0.3 m/s)."""
    t = np.asarray(t, float)
    T = np.tile(np.eye(4), (len(t), 1, 1))
    w = 2 * np.pi / 40.0
    T[:, 0, 3] = 1.5 * np.cos(w * t)
    T[:, 1, 3] = 1.0 * np.sin(w * t)
    T[:, 2, 3] = 1.3 + 0.1 * np.sin(3 * w * t)
    rv = np.stack([0.1 * np.sin(2 * w * t), 0.15 * np.cos(w * t), w * t + np.pi], -1)
    T[:, :3, :3] = Rotation.from_rotvec(rv).as_matrix()
    return T


class _LocalFaults:
    """Stand-in for the simulator's TrackerFaults: jitter always; every ~10 s a 10-30 mm jump for
    ~1 s; every ~20 s a frozen (repeated, still valid) pose for ~0.5 s; every ~60 s a loss of ~1 s
    after which a ~15 mm switching bias stays."""

    def __init__(self, seed: int, jitter_mm: float = 0.4):
        self.rng = np.random.default_rng([seed, 77])
        self.jitter = jitter_mm / 1000
        self.bias = np.eye(4)
        self.next = {"jump": self.rng.uniform(5, 15), "frozen": self.rng.uniform(10, 25),
                     "loss": self.rng.uniform(40, 70)}
        self.active: dict[str, tuple[float, np.ndarray | None]] = {}
        self.last = None

    def apply(self, t: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        T = T.copy()
        T[:, :3, 3] += self.rng.standard_normal((len(t), 3)) * self.jitter
        valid = np.ones(len(t), bool)
        for i, ti in enumerate(t):
            for kind, t_next in list(self.next.items()):
                if ti >= t_next and kind not in self.active:
                    dur = {"jump": 1.0, "frozen": 0.5, "loss": 1.0}[kind] * self.rng.uniform(0.5, 1.5)
                    off = self.rng.standard_normal(3)
                    off *= self.rng.uniform(0.01, 0.03) / np.linalg.norm(off)
                    self.active[kind] = (ti + dur, off)
                    self.next[kind] = ti + dur + {"jump": 10, "frozen": 20, "loss": 60}[kind] * self.rng.uniform(0.6, 1.4)
            Ti = self.bias @ T[i]
            if "jump" in self.active:
                Ti[:3, 3] += self.active["jump"][1]
            hold = False
            for kind in ("frozen", "loss"):
                if kind in self.active:
                    hold = True
                    if kind == "loss":
                        valid[i] = False
            for kind, (t_end, off) in list(self.active.items()):
                if ti >= t_end:
                    del self.active[kind]
                    if kind == "loss":
                        b = np.eye(4)
                        b[:3, 3] = off * (0.015 / np.linalg.norm(off))
                        self.bias = b @ self.bias
            if hold and self.last is not None:
                Ti = self.last.copy()
            T[i] = Ti
            self.last = Ti
        return T, valid

    def frame_bias(self, t: np.ndarray) -> np.ndarray:
        """The change of tracking frame (n, 4, 4) every tracker of this world sees at t (the last chunk's)."""
        return np.tile(self.bias, (len(t), 1, 1))


class _PlannedFaults:
    """The simulator's TrackerFaults fed with fault plans 2 minutes at a time as the stream advances
    (plan_faults puts one loss per planned span); finished jumps and holds are pruned so each chunk
    costs the same however long the recording runs. Losses stay: their switching bias persists."""

    BLOCK = 120.0

    def __init__(self, seed: int):
        from devices.simulator.tracker import TrackerFaults, jitter_for_seed

        self.rng = np.random.default_rng(seed)
        self.model = TrackerFaults([], jitter_mm=jitter_for_seed(seed), seed=seed)
        self.planned_to = 0.0

    def apply(self, t: np.ndarray, T: np.ndarray):
        from devices.simulator.tracker import plan_faults

        while self.planned_to < t[-1] + 1.0:
            new = plan_faults("all", self.planned_to, self.planned_to + self.BLOCK, self.rng)
            self.model.events = sorted(self.model.events + new, key=lambda e: e.t_start)
            self.planned_to += self.BLOCK
        self.model.events = [e for e in self.model.events if e.type == "loss" or e.t_end >= t[0]]
        return self.model.apply(t, T)

    def frame_bias(self, t: np.ndarray) -> np.ndarray:
        from devices.simulator.tracker import frame_biases

        return frame_biases(self.model.events, t)


def make_fault_model(seed: int):
    try:
        import devices.simulator.tracker  # noqa: F401
    except ImportError:
        return _LocalFaults(seed), "local"
    return _PlannedFaults(seed), "devices.simulator.tracker"


class SimPoseSource(PoseSource):
    """Yields samples paced on the host clock; ``device_id`` is ``sim-<seed>``."""

    name = "sim"
    tracking_frame = "sim_world"

    def __init__(self, rate_hz: float = 250.0, seed: int = 0, faults: bool = True, clock=time.monotonic,
                 chunk_s: float = 0.02):
        super().__init__(clock)
        self.rate_hz, self.seed, self.use_faults, self.chunk_s = rate_hz, seed, faults, chunk_s
        self.fault_model = None
        self.fault_source = "none"

    def open(self) -> "SimPoseSource":
        if self.use_faults:
            self.fault_model, self.fault_source = make_fault_model(self.seed)
        self._t0 = self.clock()
        self._k = 0
        return self

    def describe(self) -> dict:
        return {**super().describe(), "rate_hz": self.rate_hz, "seed": self.seed, "fault_model": self.fault_source}

    def set_reference(self, serial: str) -> bool:
        """A static reference tracker 3 m from the path's centre, with its own jitter (0.2 mm), seeing the
        same changes of tracking frame as the walking one."""
        self.reference = serial
        return True

    def _reference_poses(self, t: np.ndarray) -> np.ndarray:
        T_world_ref = np.eye(4)
        T_world_ref[:3, 3] = [-3.0, 2.0, 1.5]
        T = np.tile(T_world_ref, (len(t), 1, 1))
        T[:, :3, 3] += np.random.default_rng([self.seed, 78, self._k]).normal(0, 2e-4, (len(t), 3))
        return T if self.fault_model is None else self.fault_model.frame_bias(t) @ T

    def samples(self) -> Iterator[PoseSample]:
        dt = 1.0 / self.rate_hz
        per = max(1, int(round(self.chunk_s * self.rate_hz)))
        dev = f"sim-{self.seed}"
        while True:
            k = np.arange(self._k, self._k + per)
            t_dev = k * dt
            T = true_path(t_dev)
            valid = np.ones(per, bool)
            if self.fault_model is not None:
                T, valid = self.fault_model.apply(t_dev, T)
            T_ref = self._reference_poses(t_dev) if self.reference is not None else None
            self._k += per
            for j in range(per):
                due = self._t0 + t_dev[j]
                now = self.clock()
                if due > now:
                    time.sleep(due - now)
                t_host = max(due, self.clock()) if due > now else now
                yield PoseSample(t_host, T[j], bool(valid[j]), dev, float(t_dev[j]))
                if T_ref is not None:
                    yield PoseSample(t_host, T_ref[j], True, self.reference, float(t_dev[j]), reference=True)
