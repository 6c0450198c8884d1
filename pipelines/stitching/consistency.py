"""Image-based relative motion against the tracker's: per-pair disagreement in degrees and mm."""
from __future__ import annotations

import numpy as np


def relative_motion(T_world_ci: np.ndarray, T_world_cj: np.ndarray) -> np.ndarray:
    """T_cj_ci (4,4): maps camera-i coordinates into camera j, X_j = R X_i + t."""
    return np.linalg.inv(T_world_cj) @ T_world_ci


def pair_consistency(R: np.ndarray, t_m: np.ndarray | None, T_cj_ci_tracker: np.ndarray) -> tuple[float, float]:
    """(rotation disagreement deg, translation disagreement mm; nan when t is unknown)."""
    Rt = T_cj_ci_tracker[:3, :3]
    c = (np.trace(R.T @ Rt) - 1.0) / 2.0
    rot = float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))
    tr = float("nan") if t_m is None else float(1000.0 * np.linalg.norm(np.asarray(t_m) - T_cj_ci_tracker[:3, 3]))
    return rot, tr


def is_flagged(rot_deg: float, trans_mm: float, sigma_rot_deg: float, sigma_trans_mm: float,
               flag_rot_deg: float, flag_trans_mm: float, k_sigma: float, tracker_noise_mm: float = 1.0) -> bool:
    """A pair disagrees with the tracker when the difference exceeds both the fixed limit and
    k_sigma times the image estimate's own uncertainty (plus the tracker's jitter): a weakly
    constrained pair (few matches, far scene) must not raise a false alarm, a well-constrained one
    catches jumps down to the fixed limit."""
    lim_r = flag_rot_deg if not np.isfinite(sigma_rot_deg) else max(flag_rot_deg, k_sigma * sigma_rot_deg)
    bad = rot_deg > lim_r
    if np.isfinite(trans_mm):
        s = np.hypot(sigma_trans_mm, tracker_noise_mm) if np.isfinite(sigma_trans_mm) else 0.0
        bad = bad or trans_mm > max(flag_trans_mm, k_sigma * s)
    return bool(bad)


def summarize(rot_deg: np.ndarray, trans_mm: np.ndarray, flagged: np.ndarray) -> dict:
    """Median / 90th percentile / max of the disagreements and the number of flagged pairs."""
    rot = np.asarray(rot_deg, float)
    tr = np.asarray(trans_mm, float)
    tr = tr[np.isfinite(tr)]

    def stats(x):
        if x.size == 0:
            return {"median": None, "p90": None, "max": None}
        return {"median": float(np.median(x)), "p90": float(np.percentile(x, 90)), "max": float(x.max())}

    return {"pairs": int(rot.size), "flagged": int(np.count_nonzero(flagged)),
            "rotation_deg": stats(rot), "translation_mm": stats(tr)}


def flag_frames(pairs: list[tuple[int, int]], flagged: np.ndarray) -> dict[int, float]:
    """Per frame, the fraction of its checked pairs that were flagged; a tracker jump shows as a
    frame (or a run of frames) whose pairs with the frames before it disagree."""
    tot: dict[int, int] = {}
    bad: dict[int, int] = {}
    for (i, j), f in zip(pairs, flagged):
        for k in (i, j):
            tot[k] = tot.get(k, 0) + 1
            bad[k] = bad.get(k, 0) + int(bool(f))
    return {k: bad[k] / tot[k] for k in sorted(tot)}
