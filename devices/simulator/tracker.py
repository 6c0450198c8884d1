"""A Lighthouse-like tracker stream with the faults seen on real systems, each a family with wide ranges.

Faults (each a FaultEvent with absolute times, so a live wrapper can apply them chunk by chunk):
- jitter: always present, 0.1-0.8 mm (half white, half correlated over ~20 ms), ~0.01-0.03 deg;
- "jump": the pose snaps by 3-60 mm (and up to 0.5 deg) for 20 ms to 3 s, then snaps back
  (reflections, a base station briefly mis-solved); "step": the same without the return, until the
  next loss, of one of two kinds drawn per step (STEP_FRAME_SHARE): "device", a persistent offset of
  the solution about the moving tracker (the step's rotation turns the orientation, its translation is
  added to the position, so relative poses inside the step are not rigid), or "frame", a change of
  this tracker's tracking frame (it now solves against a base station whose calibrated pose is a little
  off): one rigid transform of the world about the tracker's position at the step's onset, the same
  jump there, relative poses inside the step unchanged. Only the camera's tracker sees a step (a
  loss's bias is the shared change of frame);
- "frozen": while occluded the driver repeats the last pose with valid still 1 (the danger);
  "hold": it repeats the position while the gyro keeps the orientation moving; "imu": it dead-reckons
  from the IMU (no optical jitter, centimetres of drift over the stretch); each then snaps back;
- "outlier": a few samples marked valid that are 5-50 mm wrong;
- "drift": warm-up drift of 0.5-5 mm per minute over the whole stream;
- "loss": valid 0 for 0.3-2 s (the last pose is repeated), and when tracking is regained the whole
  tracking frame has shifted: a switching bias (3-30 mm, 0.05-1 deg at the tracker's position when
  tracking is regained) applied to every later sample (until a next loss, in streams longer than
  ~1.5 min, replaces it with its own bias);
- timing (timing_for_seed): rates of 30-1000 Hz, time-stamp jitter and dropped samples.
The map frame = the truth's world frame = the tracking frame before any switching bias.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
from scipy.signal import lfilter
from scipy.spatial.transform import Rotation

FAULT_MODES = ("none", "jumps", "all")
# families of mode "all" (durations in s); "step" is an unreturned jump: it lasts until the next loss
FAMILY_LENGTHS = {"jump": (0.02, 3.0), "frozen": (0.1, 1.5), "hold": (0.1, 1.5), "imu": (0.3, 1.2),
                  "loss": (0.3, 2.0), "outlier": (0.0, 0.02)}
RATES_HZ = (30.0, 60.0, 90.0, 120.0, 250.0, 500.0, 1000.0)
# share of unreturned steps that are a change of tracking frame ("frame") rather than an offset about
# the moving tracker ("device"): nobody has measured it on a real Lighthouse, so both are equally likely
STEP_FRAME_SHARE = 0.5
STEP_KINDS = ("frame", "device")


@dataclass
class FaultEvent:
    type: str                 # "jump" | "step" | "frozen" | "hold" | "imu" | "loss" | "outlier" | "drift"
    t_start: float
    t_end: float
    magnitude_mm: float = 0.0     # jump/step/outlier: offset; imu: drift at the end; loss: bias at the pivot;
    magnitude_deg: float = 0.0    # drift: mm per minute. Rotations likewise (drift: deg per minute)
    T_offset: list = field(default_factory=lambda: np.eye(4).tolist())  # jump/outlier/"device" step: the
    # offset about the tracker (R <- R_J R, p <- p + t_J); "frame" step: the rigid world transform J
    # (T_tracking_tracker = J @ T, its pivot folded in); loss: the switching bias B (T_tracking_tracker =
    # B @ T_world_tracker from t_end until the next loss, if any, ends); imu/drift: the direction of the
    # drift (translation unit vector, rotation 1 deg about the drift's axis)
    step_kind: str = ""           # step: "frame" | "device" (STEP_KINDS); "" for every other type
    pivot: list | None = None     # "frame" step: the tracker's true position at the onset (J turns about it)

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


def _kinds(mode: str, dur: float, rng: np.random.Generator) -> list[str]:
    kinds: list[str] = ["jump"] * max(1, int(round(dur / 10.0)))
    if mode == "all":
        kinds += ["jump"] * int(rng.integers(0, 2))
        kinds += ["frozen", "hold", "imu", "outlier"]
        # one loss per recording of up to ~1.5 min (near its middle), about one a minute beyond
        kinds += ["loss"] * max(1, int(round(dur / 60.0)))
    return kinds


def _place(kind: str, t_start: float, t_end: float, busy: list, rng, single_loss: bool):
    dur = t_end - t_start
    margin = min(1.0, 0.1 * dur)
    lo, hi = FAMILY_LENGTHS[kind]
    for _ in range(500):
        # jump durations spread over two decades (20 ms reflections to 3 s mis-solves)
        L = float(np.exp(rng.uniform(np.log(lo), np.log(hi)))) if kind == "jump" else rng.uniform(lo, hi)
        if kind == "loss" and single_loss:
            a = rng.uniform(t_start + 0.35 * dur, t_start + 0.55 * dur)
        else:
            a = rng.uniform(t_start + margin, max(t_end - margin - L, t_start + margin))
        b = a + L
        if b > t_end - margin * 0.5:
            continue
        if all(b + 0.4 < s or a > e + 0.4 for s, e in busy):
            return a, b
    return None


def plan_faults(mode: str, t_start: float, t_end: float, rng: np.random.Generator,
                position_at=None) -> list[FaultEvent]:
    """Fault schedule for a recording on [t_start, t_end]; events do not overlap. mode: none|jumps|all.

    jumps: 3-60 mm / up to 0.5 deg for 20 ms-3 s, returning (mode "all": a third are unreturned steps that
    last until the next loss). all adds a hold of both position and orientation, a hold of the position
    with the gyro still turning, an IMU-only drift while occluded (1-5 cm over the stretch), a burst of
    wrong samples marked valid (5-50 mm), slow warm-up drift (0.5-5 mm per minute over the whole stream)
    and a loss with a switching bias up to 30 mm / 1 deg at the tracker's position when tracking is
    regained (position_at(t) -> (3,) true tracker position; None: rotate about the origin). Each step's
    kind ("frame" with probability STEP_FRAME_SHARE, else "device") comes from a child of rng's seed
    (rng.spawn), so it takes no draw from rng: every other draw is as before the kinds existed."""
    if mode not in FAULT_MODES:
        from scanmap.errors import ScanmapError
        raise ScanmapError(f"unknown fault mode {mode!r} (expected one of {', '.join(FAULT_MODES)})")
    if mode == "none":
        return []
    dur = t_end - t_start
    kinds = _kinds(mode, dur, rng)
    events: list[FaultEvent] = []
    busy: list[tuple[float, float]] = []
    single_loss = kinds.count("loss") == 1
    kind_rng = rng.spawn(1)[0]
    for k in sorted(kinds, key=lambda k: k != "loss"):    # the loss first, near the middle
        ab = _place(k, t_start, t_end, busy, rng, single_loss)
        if ab is None:
            continue        # a very short recording: skip what does not fit
        a, b = ab
        if k == "outlier":
            b = a + max(b - a, 1e-4)
        busy.append((a, b))
        events.append(_make_event(k, a, b, mode, rng, position_at, kind_rng))
    if mode == "all":
        rate = rng.uniform(0.5, 5.0)
        T = _rigid(_unit(rng) * np.deg2rad(1.0), _unit(rng))
        events.append(FaultEvent("drift", t_start, t_end, rate, rng.uniform(0.0, 0.05), T.tolist()))
    events.sort(key=lambda e: e.t_start)
    _end_steps(events, t_end)
    return events


def _make_event(k: str, a: float, b: float, mode: str, rng, position_at, kind_rng) -> FaultEvent:
    if k == "jump":
        mm = rng.uniform(3, 60)
        deg = rng.uniform(0.0, 0.5)
        T = _rigid(_unit(rng) * np.deg2rad(deg), _unit(rng) * mm / 1000)
        # jumps act about the current tracker position (a mis-solved pose, not a moved frame)
        if not (mode == "all" and rng.uniform() < 1 / 3):
            return FaultEvent("jump", a, b, mm, deg, T.tolist())
        if kind_rng.uniform() >= STEP_FRAME_SHARE:
            return FaultEvent("step", a, b, mm, deg, T.tolist(), step_kind="device")
        pivot = np.zeros(3) if position_at is None else np.asarray(position_at(a), float)
        J = _rigid(Rotation.from_matrix(T[:3, :3]).as_rotvec(), T[:3, 3], pivot)   # the same jump at the pivot
        return FaultEvent("step", a, b, mm, deg, J.tolist(), step_kind="frame", pivot=pivot.tolist())
    if k == "outlier":
        mm = rng.uniform(5, 50)
        return FaultEvent("outlier", a, b, mm, 0.0, _rigid(np.zeros(3), _unit(rng) * mm / 1000).tolist())
    if k == "imu":
        mm, deg = rng.uniform(10, 50), rng.uniform(0.0, 0.5)
        return FaultEvent("imu", a, b, mm, deg, _rigid(_unit(rng) * np.deg2rad(1.0), _unit(rng)).tolist())
    if k == "loss":
        mm = float(rng.uniform(3, 30))
        deg = float(rng.uniform(0.05, 1.0))
        pivot = np.zeros(3) if position_at is None else np.asarray(position_at(b), float)
        return FaultEvent("loss", a, b, mm, deg, _rigid(_unit(rng) * np.deg2rad(deg), _unit(rng) * mm / 1000, pivot).tolist())
    return FaultEvent(k, a, b)


def _end_steps(events: list[FaultEvent], t_end: float) -> None:
    """An unreturned step lasts until the next loss begins (then the loss's bias replaces it)."""
    for e in events:
        if e.type == "step":
            e.t_end = min((f.t_start for f in events if f.type == "loss" and f.t_start > e.t_start), default=t_end)


class TrackerFaults:
    """Streaming fault model: feed the true T_world_tracker in time order, chunk by chunk (arrays in,
    arrays out); state (last output, correlated jitter, random streams) carries over between calls.

        faults = TrackerFaults(events, jitter_mm=0.4, seed=1)
        T_tracking_tracker, valid = faults.apply(t, T_world_tracker)
        t_stamped, keep = faults.stamps(t)      # time-stamp jitter and dropped samples
    """

    def __init__(self, events: list[FaultEvent], jitter_mm: float = 0.4, jitter_deg: float | None = None,
                 seed: int = 0, rate_hz: float = 250.0, jitter_tau_s: float = 0.02, stamp_jitter_s: float = 0.0,
                 drop_share: float = 0.0):
        self.events = sorted(events, key=lambda e: e.t_start)
        self.jitter_m = jitter_mm / 1000.0
        self.jitter_rad = np.deg2rad(jitter_deg if jitter_deg is not None else 0.04 * jitter_mm)
        self.rng = np.random.default_rng([seed, 404])
        self.stamp_rng = np.random.default_rng([seed, 405])
        self.stamp_jitter_s, self.drop_share = float(stamp_jitter_s), float(drop_share)
        self.alpha = float(np.exp(-1.0 / (rate_hz * jitter_tau_s)))
        self._zi = np.zeros((1, 6))
        self._last_T: np.ndarray | None = None     # last output pose (for holds)
        self._last_stamp = -np.inf

    def _jitter(self, n: int) -> np.ndarray:
        # one draw per sample (12 numbers) so chunked calls give the same stream as one call
        z = self.rng.standard_normal((n, 12))
        white, drive = z[:, :6], z[:, 6:] * np.sqrt(1 - self.alpha ** 2)
        corr, zf = lfilter([1.0], [1.0, -self.alpha], drive, axis=0, zi=self._zi * self.alpha)
        self._zi = zf / self.alpha if self.alpha > 0 else zf
        return np.sqrt(0.5) * (white + corr)

    def stamps(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Stored time stamps (t + jitter, kept increasing) and which samples reach the host (n,) bool."""
        t = np.asarray(t, float)
        z = self.stamp_rng.standard_normal(len(t))
        u = self.stamp_rng.uniform(size=len(t))
        ts = t + self.stamp_jitter_s * z
        ts = np.maximum.accumulate(np.maximum(ts, self._last_stamp + 1e-6)) if len(ts) else ts
        ts = ts + 1e-9 * np.arange(len(ts))           # strictly increasing
        if len(ts):
            self._last_stamp = float(ts[-1])
        return ts, u >= self.drop_share

    def apply(self, t: np.ndarray, T_world_tracker: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """t (n,) increasing, T_world_tracker (n,4,4) true -> (T_tracking_tracker (n,4,4), valid (n,) bool)."""
        t = np.asarray(t, float)
        n = len(t)
        T_true = np.asarray(T_world_tracker, float)
        T = T_true.copy()
        valid = np.ones(n, bool)
        if n == 0:
            return T, valid
        j = self._jitter(n)
        dR = Rotation.from_rotvec(j[:, 3:] * self.jitter_rad).as_matrix()
        T[:, :3, :3] = T[:, :3, :3] @ dR
        T[:, :3, 3] += j[:, :3] * self.jitter_m
        # the solution without the jitter but with every offset in force (a step, a loss's bias, the
        # drift): where dead reckoning starts from, as a real tracker integrates from its last output
        T_clean = T_true.copy()
        hold_both, hold_pos = np.zeros(n, bool), np.zeros(n, bool)
        for e in self.events:
            inside = (t >= e.t_start) & (t < e.t_end)
            if e.type == "step" and e.step_kind == "frame" and inside.any():
                J = np.asarray(e.T_offset)       # a change of frame: relative poses stay rigid
                T[inside] = J @ T[inside]
                T_clean[inside] = J @ T_clean[inside]
            elif e.type in ("jump", "step", "outlier") and inside.any():
                Tj = np.asarray(e.T_offset)
                # offset about the tracker's own position: the jump is magnitude_mm
                for X in (T, T_clean):
                    X[inside, :3, :3] = Tj[:3, :3] @ X[inside, :3, :3]
                    X[inside, :3, 3] += Tj[:3, 3]
            elif e.type == "loss":
                # the tracking frame after this loss is B relative to the world, until the next loss
                # replaces it (biases do not accumulate: the solution flips, it does not random-walk)
                B = np.asarray(e.T_offset)
                nxt = next((f.t_end for f in self.events if f.type == "loss" and f.t_start > e.t_start), np.inf)
                after = (t >= e.t_end) & (t < nxt)
                if after.any():
                    T[after] = B @ T[after]
                    T_clean[after] = B @ T_clean[after]
                valid[inside] = False
                hold_both |= inside
            elif e.type == "frozen":
                hold_both |= inside
            elif e.type == "hold":
                hold_pos |= inside
            elif e.type == "imu" and inside.any():
                T[inside] = self._dead_reckoned(e, t[inside], T_clean[inside], T[inside])
            elif e.type == "drift":
                self._drift(e, t, T)
                self._drift(e, t, T_clean)
        T = self._hold(T, hold_both, hold_pos)
        self._last_T = T[-1].copy()
        return T, valid

    @staticmethod
    def _dead_reckoned(e: FaultEvent, t: np.ndarray, T_true: np.ndarray, T_out: np.ndarray) -> np.ndarray:
        """IMU-only pose while occluded: no optical jitter, position drifting quadratically to
        magnitude_mm at the end, orientation drifting linearly to magnitude_deg, from T_true: the
        solution with the offsets in force (inside an unreturned step, after a loss's bias: it used to
        start from the truth itself, a snap of the step's or the bias's size the stream analysis then
        paired with the step's onset as a jump, seed 4073)."""
        D = np.asarray(e.T_offset)
        s = (t - e.t_start) / max(e.t_end - e.t_start, 1e-9)
        axis = Rotation.from_matrix(D[:3, :3]).as_rotvec()
        axis = axis / max(np.linalg.norm(axis), 1e-12)
        out = T_true.copy()
        R = Rotation.from_rotvec(np.outer(s * np.deg2rad(e.magnitude_deg), axis)).as_matrix()
        out[:, :3, :3] = R @ T_true[:, :3, :3]
        out[:, :3, 3] = T_true[:, :3, 3] + np.outer(s ** 2 * e.magnitude_mm / 1000, D[:3, 3])
        return out

    @staticmethod
    def _drift(e: FaultEvent, t: np.ndarray, T: np.ndarray) -> None:
        """Warm-up drift: the solution creeps at magnitude_mm per minute (and magnitude_deg per minute)."""
        D = np.asarray(e.T_offset)
        m = (t - e.t_start) / 60.0
        axis = Rotation.from_matrix(D[:3, :3]).as_rotvec()
        axis = axis / max(np.linalg.norm(axis), 1e-12)
        T[:, :3, :3] = Rotation.from_rotvec(np.outer(m * np.deg2rad(e.magnitude_deg), axis)).as_matrix() @ T[:, :3, :3]
        T[:, :3, 3] += np.outer(m * e.magnitude_mm / 1000, D[:3, 3])

    def _hold(self, T: np.ndarray, hold_both: np.ndarray, hold_pos: np.ndarray) -> np.ndarray:
        """Held samples repeat the last output before the hold began exactly (no jitter): the whole pose,
        or (hold_pos) only the position while the gyro keeps the orientation moving."""
        n = len(T)
        idx = np.arange(n)
        for mask, part in ((hold_both, slice(None)), (hold_pos, np.s_[:3, 3])):
            if not mask.any():
                continue
            src = np.maximum.accumulate(np.where(mask, -1, idx))
            first = src < 0
            if first.any():
                prev = self._last_T if self._last_T is not None else T[np.argmin(mask)]
                for i in np.flatnonzero(first):
                    T[i][part] = prev[part]
            rest = np.flatnonzero(~first & mask)
            for i in rest:
                T[i][part] = T[src[i]][part]
        return T


def frame_biases(events: list[FaultEvent], t: np.ndarray) -> np.ndarray:
    """The switching bias B (n, 4, 4) in force at times t (n,) (identity before the first loss): the
    change of tracking frame every tracker of the same base stations sees (as TrackerFaults.apply)."""
    t = np.asarray(t, float)
    B = np.tile(np.eye(4), (len(t), 1, 1))
    for e in sorted((e for e in events if e.type == "loss"), key=lambda e: e.t_end):
        B[t >= e.t_end] = np.asarray(e.T_offset)     # in time order: a later loss replaces the bias
    return B


def jitter_for_seed(seed: int) -> float:
    """Per-recording jitter level (mm) drawn in 0.1-0.8 mm."""
    return float(np.random.default_rng([seed, 505]).uniform(0.1, 0.8))


def timing_for_seed(seed: int) -> dict:
    """Per-recording tracker timing of mode "all": rate (30-1000 Hz), time-stamp jitter (0-1 ms, at
    most a fifth of the sample interval) and share of dropped samples (0-10 %)."""
    rng = np.random.default_rng([seed, 506])
    rate = float(rng.choice(RATES_HZ))
    return {"rate_hz": rate, "stamp_jitter_s": float(min(rng.uniform(0, 1e-3), 0.2 / rate)),
            "drop_share": float(rng.uniform(0, 0.1))}
