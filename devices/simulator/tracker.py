"""A 250 Hz Lighthouse-like tracker stream with the faults seen on real systems.

Faults (each a FaultEvent with absolute times, so a live wrapper can apply them chunk by chunk):
- jitter: always present, 0.1-0.8 mm (half white, half correlated over ~20 ms), ~0.01-0.03 deg;
- "jump": the pose snaps by 10-30 mm (and up to 0.3 deg) for 0.5-1.5 s, then snaps back
  (reflections, a base station briefly mis-solved);
- "frozen": while occluded the driver repeats the last pose with valid still 1 (the danger) for
  0.2-0.8 s, then the pose snaps back to the moving truth;
- "loss": valid 0 for 0.5-2 s (the last pose is repeated), and when tracking is regained the whole
  tracking frame has shifted: a switching bias (~15 mm, ~0.3 deg at the tracker's position when
  tracking is regained) applied to every later sample (until a next loss, in streams longer than
  ~1.5 min, replaces it with its own bias).
The map frame = the truth's world frame = the tracking frame before any switching bias.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
from scipy.signal import lfilter
from scipy.spatial.transform import Rotation

FAULT_MODES = ("none", "jumps", "all")


@dataclass
class FaultEvent:
    type: str                 # "jump" | "frozen" | "loss"
    t_start: float
    t_end: float
    magnitude_mm: float = 0.0     # translation of the jump / of the switching bias at the pivot
    magnitude_deg: float = 0.0    # rotation of the jump / of the switching bias
    T_offset: list = field(default_factory=lambda: np.eye(4).tolist())  # jump: T applied in tracking
    # frame to the pose; loss: the switching bias B (T_tracking_tracker = B @ T_world_tracker from
    # t_end until the next loss, if any, ends)

    def to_dict(self) -> dict:
        return asdict(self)


def _rigid(rotvec: np.ndarray, t: np.ndarray, pivot: np.ndarray | None = None) -> np.ndarray:
    T = np.eye(4)
    R = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, :3] = R
    c = np.zeros(3) if pivot is None else np.asarray(pivot, float)
    T[:3, 3] = c - R @ c + t
    return T


def _unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def plan_faults(mode: str, t_start: float, t_end: float, rng: np.random.Generator,
                position_at=None) -> list[FaultEvent]:
    """Fault schedule for a recording on [t_start, t_end]; events do not overlap. mode: none|jumps|all.

    position_at(t) -> (3,) true tracker position: the switching bias rotates about the tracker's position
    when tracking is regained, so the pose is off by the stated ~15 mm / ~0.3 deg there (and the error
    changes by ~5 mm per metre the tracker later moves away). None: rotate about the origin."""
    if mode not in FAULT_MODES:
        from scanmap.errors import ScanmapError
        raise ScanmapError(f"unknown fault mode {mode!r} (expected one of {', '.join(FAULT_MODES)})")
    if mode == "none":
        return []
    dur = t_end - t_start
    kinds: list[str] = ["jump"] * max(1, int(round(dur / 10.0)))
    if mode == "all":
        kinds += ["frozen"] * max(1, int(round(dur / 20.0)))
        # one loss per recording of up to ~1.5 min (near its middle), about one a minute beyond
        kinds += ["loss"] * max(1, int(round(dur / 60.0)))
    lengths = {"jump": (0.5, 1.5), "frozen": (0.2, 0.8), "loss": (0.5, 2.0)}

    # the loss goes near the middle, so the bias affects a good part of the recording
    events: list[FaultEvent] = []
    busy: list[tuple[float, float]] = []
    order = sorted(kinds, key=lambda k: k != "loss")
    single_loss = kinds.count("loss") == 1
    margin = min(1.0, 0.1 * dur)
    for k in order:
        lo, hi = lengths[k]
        for _ in range(500):
            L = rng.uniform(lo, hi)
            if k == "loss" and single_loss:
                a = rng.uniform(t_start + 0.35 * dur, t_start + 0.55 * dur)
            else:
                a = rng.uniform(t_start + margin, max(t_end - margin - L, t_start + margin))
            b = a + L
            if b > t_end - margin * 0.5:
                continue
            if all(b + 0.4 < s or a > e + 0.4 for s, e in busy):
                break
        else:
            continue        # a very short recording: skip what does not fit
        busy.append((a, b))
        if k == "jump":
            mm = rng.uniform(10, 30)
            deg = rng.uniform(0.0, 0.3)
            T = _rigid(_unit(rng) * np.deg2rad(deg), _unit(rng) * mm / 1000)
            # jumps act about the current tracker position (a mis-solved pose, not a moved frame)
            events.append(FaultEvent("jump", a, b, mm, deg, T.tolist()))
        elif k == "frozen":
            events.append(FaultEvent("frozen", a, b))
        else:
            mm = float(np.clip(rng.normal(15, 3), 8, 25))
            deg = float(np.clip(rng.normal(0.3, 0.05), 0.15, 0.45))
            pivot = np.zeros(3) if position_at is None else np.asarray(position_at(b), float)
            T = _rigid(_unit(rng) * np.deg2rad(deg), _unit(rng) * mm / 1000, pivot)
            events.append(FaultEvent("loss", a, b, mm, deg, T.tolist()))
    events.sort(key=lambda e: e.t_start)
    return events


class TrackerFaults:
    """Streaming fault model: feed the true T_world_tracker in time order, chunk by chunk (arrays in,
    arrays out); state (last output, correlated jitter, random stream) carries over between calls.

        faults = TrackerFaults(events, jitter_mm=0.4, seed=1)
        T_tracking_tracker, valid = faults.apply(t, T_world_tracker)
    """

    def __init__(self, events: list[FaultEvent], jitter_mm: float = 0.4, jitter_deg: float | None = None,
                 seed: int = 0, rate_hz: float = 250.0, jitter_tau_s: float = 0.02):
        self.events = sorted(events, key=lambda e: e.t_start)
        self.jitter_m = jitter_mm / 1000.0
        self.jitter_rad = np.deg2rad(jitter_deg if jitter_deg is not None else 0.04 * jitter_mm)
        self.rng = np.random.default_rng([seed, 404])
        self.alpha = float(np.exp(-1.0 / (rate_hz * jitter_tau_s)))
        self._zi = np.zeros((1, 6))
        self._last_T: np.ndarray | None = None     # last output pose (for frozen / loss holds)

    def _jitter(self, n: int) -> np.ndarray:
        # one draw per sample (12 numbers) so chunked calls give the same stream as one call
        z = self.rng.standard_normal((n, 12))
        white, drive = z[:, :6], z[:, 6:] * np.sqrt(1 - self.alpha ** 2)
        corr, zf = lfilter([1.0], [1.0, -self.alpha], drive, axis=0, zi=self._zi * self.alpha)
        self._zi = zf / self.alpha if self.alpha > 0 else zf
        return np.sqrt(0.5) * (white + corr)

    def apply(self, t: np.ndarray, T_world_tracker: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """t (n,) increasing, T_world_tracker (n,4,4) true -> (T_tracking_tracker (n,4,4), valid (n,) bool)."""
        t = np.asarray(t, float)
        n = len(t)
        T = np.array(T_world_tracker, float, copy=True)
        valid = np.ones(n, bool)
        if n == 0:
            return T, valid
        j = self._jitter(n)
        dR = Rotation.from_rotvec(j[:, 3:] * self.jitter_rad).as_matrix()
        T[:, :3, :3] = T[:, :3, :3] @ dR
        T[:, :3, 3] += j[:, :3] * self.jitter_m
        hold = np.zeros(n, bool)
        for e in self.events:
            inside = (t >= e.t_start) & (t < e.t_end)
            if e.type == "jump" and inside.any():
                Tj = np.asarray(e.T_offset)
                # offset about the tracker's own position: p' = p + R_j (..) so the jump is magnitude_mm
                T[inside, :3, :3] = Tj[:3, :3] @ T[inside, :3, :3]
                T[inside, :3, 3] += Tj[:3, 3]
            elif e.type == "loss":
                # the tracking frame after this loss is B relative to the world, until the next loss
                # replaces it (biases do not accumulate: the solution flips, it does not random-walk)
                B = np.asarray(e.T_offset)
                nxt = next((f.t_end for f in self.events if f.type == "loss" and f.t_start > e.t_start), np.inf)
                after = (t >= e.t_end) & (t < nxt)
                if after.any():
                    T[after] = B @ T[after]
            if e.type in ("frozen", "loss"):
                hold |= inside
            if e.type == "loss":
                valid[inside] = False
        if hold.any():
            # a held sample repeats the last output before the hold began (exact repeats, no jitter)
            idx = np.arange(n)
            src = np.where(hold, -1, idx)
            src = np.maximum.accumulate(src)
            first = src < 0
            if first.any():
                prev = self._last_T if self._last_T is not None else T[np.argmin(hold)]
                T[first] = prev
            T[~first & hold] = T[src[~first & hold]]
        self._last_T = T[-1].copy()
        return T, valid


def jitter_for_seed(seed: int) -> float:
    """Per-recording jitter level (mm) drawn in 0.1-0.8 mm."""
    return float(np.random.default_rng([seed, 505]).uniform(0.1, 0.8))
