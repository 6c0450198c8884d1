"""Figure of merit of one device's solved poses: can this recording be trusted, and if not, why.

Share of time with a valid pose, median angle residual, base stations seen and used, jumps, the
cycles without a pose by reason, stations dropped as contradicting the others; and a verdict with
its reasons, in the manner of `scanmap tracker-check`.

Jumps: the position of each valid pose against a straight line through the valid poses of the
0.1 s before it; a miss of more than `jump_mm` (and of 8 times the stream's own robust miss) is a
jump. At 50 Hz a hand-held tracker's acceleration moves it about 2 mm off such a line, a
Lighthouse jump 5 to 30 mm.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from .basestation import BaseStation
from .solver import STATUS_NAMES, PoseSolution


@dataclass
class MeritConfig:
    cover_s: float = 0.05          # a valid pose vouches for this long either side of it
    jump_mm: float = 5.0
    history_s: float = 0.1
    min_valid_share: float = 0.9   # verdicts: "good" needs this share of time ...
    max_median_mrad: float = 2.0   # ... this median residual ...
    max_jumps_per_min: float = 2.0 # ... and no more jumps than this
    usable_share: float = 0.5      # below this share: "not usable"


@dataclass
class FigureOfMerit:
    device: str
    duration_s: float
    poses: int
    valid: int
    valid_share: float               # share of the device's time span covered by valid poses
    median_rms_mrad: float
    p95_rms_mrad: float
    rate_hz: float                   # valid poses per second of covered time
    stations_seen: list[str]
    stations_used: list[str]
    jumps: list[dict] = field(default_factory=list)
    no_pose: dict = field(default_factory=dict)     # reason -> cycles
    station_events: list[str] = field(default_factory=list)
    verdict: str = ""
    reasons: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return asdict(self)


def covered_share(t_valid: np.ndarray, span: tuple[float, float], half: float) -> float:
    """Share of [span] within `half` s of a valid pose time (the union of the intervals)."""
    t0, t1 = span
    if t1 <= t0 or len(t_valid) == 0:
        return 0.0
    t = np.sort(np.asarray(t_valid, float))
    a = np.clip(t - half, t0, t1)
    b = np.clip(t + half, t0, t1)
    # union of sorted intervals: each adds its length less the overlap with the running end
    end = np.maximum.accumulate(b)
    prev_end = np.r_[t0, end[:-1]]
    return float(np.sum(np.clip(b - np.maximum(a, prev_end), 0, None)) / (t1 - t0))


def find_jumps(t: np.ndarray, p: np.ndarray, cfg: MeritConfig) -> list[dict]:
    """Jumps in valid positions p (n,3) m at times t (n,): misses of a line through the recent past."""
    n = len(t)
    if n < 4:
        return []
    # least-squares line through the valid poses of the last `history_s` before each one, from running
    # sums (time taken relative to t[0] for conditioning), evaluated at its time
    dt = float(np.median(np.diff(t)))
    lo = np.searchsorted(t, t - max(cfg.history_s, 5.5 * dt))       # at least five poses (30 Hz LH1)
    idx = np.arange(n)
    cnt = idx - lo
    tt = t - t[0]
    c = lambda x: np.concatenate([np.zeros((1,) + x.shape[1:]), np.cumsum(x, axis=0)])
    S1, St, Stt = c(np.ones(n)), c(tt), c(tt * tt)
    Sp, Stp = c(p), c(tt[:, None] * p)
    win = lambda S: S[idx] - S[lo]
    n_, st, stt, sp, stp = win(S1), win(St), win(Stt), win(Sp), win(Stp)
    den = n_ * stt - st * st
    ok = (cnt >= 3) & (np.abs(den) > 1e-12)
    den = np.where(ok, den, 1.0)
    slope = (n_[:, None] * stp - st[:, None] * sp) / den[:, None]
    icpt = (sp - slope * st[:, None]) / np.where(ok, n_, 1.0)[:, None]
    miss = np.where(ok, np.linalg.norm(icpt + slope * tt[:, None] - p, axis=1), np.nan)
    m = miss[np.isfinite(miss)]
    if len(m) == 0:
        return []
    thr = max(cfg.jump_mm / 1000, 8 * 1.4826 * float(np.median(m)))
    out = []
    for i in np.flatnonzero(miss > thr):
        if out and t[i] - out[-1]["t"] < max(cfg.history_s, 5.5 * dt):
            continue                                    # the line still leans on the jump itself
        out.append({"t": float(t[i]), "size_mm": float(miss[i] * 1000)})
    return out


def _names(stations: list[BaseStation], idx) -> list[str]:
    return [f"ch{stations[int(k)].channel}" for k in idx if 0 <= int(k) < len(stations)]


def figure_of_merit(device: str, sol: PoseSolution, stations: list[BaseStation], span: tuple[float, float],
                    stations_seen: list[int], cfg: MeritConfig | None = None) -> FigureOfMerit:
    v = sol.valid
    used = []
    if sol.station_rms is not None and v.any():
        used = [k for k in range(sol.station_rms.shape[1]) if np.isfinite(sol.station_rms[v, k]).any()]
    no_pose = {k: n for k, n in sol.status_counts().items() if k != "valid"}
    return _figure(device, len(sol), sol.t[v], sol.rms_rad[v], sol.T_world_obj[v][:, :3, 3], used, no_pose,
                   sol.station_events, stations, span, stations_seen, cfg)


def _figure(device: str, n: int, t_valid: np.ndarray, rms_valid: np.ndarray, p_valid: np.ndarray, used: list[int],
            no_pose: dict, events: list, stations: list[BaseStation], span: tuple[float, float],
            stations_seen: list[int], cfg: MeritConfig | None) -> FigureOfMerit:
    """The figure of `n` cycles from their valid ones' times (k,), residuals (k,) rad and positions (k,3) m."""
    cfg = cfg or MeritConfig()
    dur = float(span[1] - span[0])
    share = covered_share(t_valid, span, cfg.cover_s)
    rms = np.asarray(rms_valid, float) * 1e3
    jumps = find_jumps(np.asarray(t_valid, float), np.asarray(p_valid, float), cfg)
    ev = [f"{kind} base station ch{stations[k].channel} at {t - span[0]:.2f} s "
          + (f"(its angles fit the new pose to {off * 1e3:.2f} mrad)" if kind == "relocalised" else
             f"(off the others by {off * 1e3:.1f} mrad)") for t, k, kind, off in events]
    fm = FigureOfMerit(device, dur, n, len(t_valid), share,
                       float(np.median(rms)) if len(rms) else float("nan"),
                       float(np.percentile(rms, 95)) if len(rms) else float("nan"),
                       float(len(t_valid) / (share * dur)) if share * dur > 0 else 0.0,
                       _names(stations, stations_seen), _names(stations, sorted(used)), jumps, no_pose, ev)
    _verdict(fm, cfg)
    return fm


class MeritParts:
    """What a device's figure of merit needs of its poses, gathered segment by segment (`add`), so that a long
    recording streamed out (offline.solve_file's `sink`) need not hold its poses: per cycle 26 bytes (time,
    residual, status; the valid ones' positions in float32, micrometres at a few metres), not the ~500 of a
    solved cycle."""

    def __init__(self):
        self.t, self.rms, self.p, self.status, self.used = [], [], [], [], set()
        self.n, self.counts, self.events, self.span = 0, {}, [], (np.inf, -np.inf)

    def add(self, sol: PoseSolution, keep: np.ndarray, span: tuple[float, float]) -> None:
        """The cycles of `sol` where `keep` (n,) bool, of a segment covering `span` of the device's time."""
        s = sol.select(keep)
        v = s.valid
        self.n += len(s)
        self.t.append(s.t[v])
        self.rms.append(s.rms_rad[v].astype(np.float32))
        self.p.append(s.T_world_obj[v][:, :3, 3].astype(np.float32))
        for k, c in s.status_counts().items():
            self.counts[k] = self.counts.get(k, 0) + c
        if s.station_rms is not None and v.any():
            self.used.update(int(k) for k in np.flatnonzero(np.isfinite(s.station_rms[v]).any(axis=0)))
        self.events = list(sol.station_events)     # (cumulative: the solver's whole list so far)
        self.span = (min(self.span[0], span[0]), max(self.span[1], span[1]))

    def figure(self, device: str, stations: list[BaseStation], stations_seen: list[int],
               cfg: MeritConfig | None = None) -> FigureOfMerit:
        cat = lambda a, shape: np.concatenate(a) if a else np.zeros(shape)
        no_pose = {k: self.counts[k] for k in STATUS_NAMES.values() if k in self.counts and k != "valid"}
        span = self.span if np.isfinite(self.span[0]) else (0.0, 0.0)
        return _figure(device, self.n, cat(self.t, 0), cat(self.rms, 0), cat(self.p, (0, 3)), sorted(self.used),
                       no_pose, self.events, stations, span, stations_seen, cfg)


def _verdict(fm: FigureOfMerit, cfg: MeritConfig) -> None:
    reasons = []
    if fm.valid_share < cfg.min_valid_share:
        reasons.append(f"valid poses over {fm.valid_share:.0%} of the time (want {cfg.min_valid_share:.0%})")
    if not np.isfinite(fm.median_rms_mrad) or fm.median_rms_mrad > cfg.max_median_mrad:
        reasons.append(f"median angle residual {fm.median_rms_mrad:.2f} mrad (want <= {cfg.max_median_mrad})")
    per_min = len(fm.jumps) / max(fm.duration_s / 60, 1e-9)
    if fm.jumps and per_min > cfg.max_jumps_per_min:
        reasons.append(f"{len(fm.jumps)} jump(s) ({per_min:.1f}/min), largest "
                       f"{max(j['size_mm'] for j in fm.jumps):.1f} mm")
    if len(fm.stations_used) < 2:
        reasons.append(f"{len(fm.stations_used)} base station(s) used: depth along the view is poorly constrained")
    if fm.station_events:
        reasons.append("base station(s) dropped for contradicting the others: " + "; ".join(fm.station_events))
    if fm.valid_share < cfg.usable_share or not np.isfinite(fm.median_rms_mrad):
        fm.verdict = "NOT usable"
    elif reasons:
        fm.verdict = "usable with care"
    else:
        fm.verdict = "trusted"
    fm.reasons = reasons


def format_merit(fm: FigureOfMerit) -> str:
    """A few lines for the terminal."""
    lines = [f"{fm.device}: {fm.verdict}: valid {fm.valid}/{fm.poses} poses over {fm.valid_share:.1%} of "
             f"{fm.duration_s:.1f} s ({fm.rate_hz:.0f} Hz), residual median {fm.median_rms_mrad:.3f} / p95 "
             f"{fm.p95_rms_mrad:.3f} mrad, stations seen {','.join(fm.stations_seen) or '-'} used "
             f"{','.join(fm.stations_used) or '-'}, jumps {len(fm.jumps)}"]
    if fm.no_pose:
        lines.append("  no pose: " + ", ".join(f"{k} {n}" for k, n in fm.no_pose.items()))
    lines += [f"  - {r}" for r in fm.reasons]
    return "\n".join(lines)
