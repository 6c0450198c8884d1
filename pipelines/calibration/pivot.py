"""Pivot calibration of a probe tip on a tracker, and rest detection in a probe's pose stream.

While the tip rests in a divot and the probe is swung about it, the tracker's origin moves on a sphere
centred on the divot; the sphere fit gives the pivot point, and each pose maps it back to the same tip
offset in the tracker frame.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from scanmap.errors import ScanmapError

# evaluations of one shape fit (sphere, cylinder axis): probed shapes converge in tens; points metres apart
# (a typo in a coordinate) made the fits crawl through scipy's defaults (400-2000 evaluations, ~1 s)
MAX_FIT_NFEV = 100


def extent_m(p: np.ndarray) -> float:
    """Largest side of the bounding box of points (n, 3), in metres (said when a fit fails)."""
    return float(np.max(p.max(axis=0) - p.min(axis=0)))


def fit_sphere(p: np.ndarray):
    """Least-squares sphere through points p (n,3), n >= 4: algebraic fit, then geometric refinement.

    Returns (center (3,), radius, rms_m)."""
    p = np.asarray(p, float)
    if len(p) < 4:
        raise ScanmapError(f"sphere fit needs at least 4 points, got {len(p)}")
    # |p|^2 = 2 c.p + (r^2 - |c|^2): linear in (c, k)
    M = np.hstack([2 * p, np.ones((len(p), 1))])
    sol, *_ = np.linalg.lstsq(M, (p ** 2).sum(1), rcond=None)
    c0 = sol[:3]
    r0 = np.sqrt(max(sol[3] + c0 @ c0, 1e-12))
    sv = np.linalg.svd(p - p.mean(0), compute_uv=False)
    if sv[-1] < 1e-6 * max(sv[0], 1e-12):
        raise ScanmapError("sphere fit: points are coplanar; swing the probe in two directions")

    def fun(x):
        return np.linalg.norm(p - x[:3], axis=1) - x[3]

    # bounded: a point metres off the others ran 400 steps
    s = least_squares(fun, np.r_[c0, r0], method="lm", max_nfev=MAX_FIT_NFEV)
    if s.status <= 0:
        raise ScanmapError(f"sphere fit: no convergence within {MAX_FIT_NFEV} evaluations; the {len(p)} points "
                           f"span {extent_m(p):.3g} m: check them")
    c, r = s.x[:3], abs(s.x[3])
    return c, float(r), float(np.sqrt(np.mean(fun(np.r_[c, r]) ** 2)))


@dataclass
class PivotResult:
    p_tracker_tip: np.ndarray   # (3,) tip in the tracker frame
    p_tracking_pivot: np.ndarray  # (3,) divot in the tracking frame
    rms_mm: float               # tip scatter: |T_i p_tip - pivot| RMS
    max_mm: float
    sphere_rms_mm: float
    n_poses: int
    spread_deg: float           # largest angle between two orientations used (conditioning)

    def to_dict(self):
        return {"p_tracker_tip": self.p_tracker_tip.tolist(), "p_tracking_pivot": self.p_tracking_pivot.tolist(),
                "rms_mm": self.rms_mm, "max_mm": self.max_mm, "sphere_rms_mm": self.sphere_rms_mm,
                "n_poses": self.n_poses, "spread_deg": self.spread_deg}


def pivot_calibration(T_tracking_tracker: np.ndarray, min_spread_deg: float = 20.0) -> PivotResult:
    """T_tracking_tracker (n,4,4) sampled while the tip rests in a divot. Sphere fit of the tracker origins
    for the pivot, then the tip offset and the pivot jointly refined by linear least squares
    ``R_i p_tip + t_i = p_pivot``."""
    T = np.asarray(T_tracking_tracker, float)
    n = len(T)
    if n < 6:
        raise ScanmapError(f"pivot calibration needs at least 6 poses, got {n}")
    R, t = T[:, :3, :3], T[:, :3, 3]
    z = R[:, :, 2]
    spread = float(np.degrees(np.arccos(np.clip(z @ z.T, -1, 1)).max()))
    if spread < min_spread_deg:
        raise ScanmapError(f"pivot calibration: the probe turned only {spread:.1f} deg (need >= {min_spread_deg}); "
                           "swing it further about the divot")
    c, _, sph_rms = fit_sphere(t)
    # linear refinement of both unknowns (the sphere centre alone ignores orientation)
    M = np.concatenate([R, -np.broadcast_to(np.eye(3), (n, 3, 3))], axis=2).reshape(3 * n, 6)
    sol, *_ = np.linalg.lstsq(M, -t.reshape(-1), rcond=None)
    p_tip, p_piv = sol[:3], sol[3:]
    if not np.all(np.isfinite(sol)):
        p_tip = np.mean(np.einsum("nji,nj->ni", R, c - t), axis=0)
        p_piv = c
    err = np.linalg.norm(np.einsum("nij,j->ni", R, p_tip) + t - p_piv, axis=1)
    return PivotResult(p_tip, p_piv, 1e3 * float(np.sqrt(np.mean(err ** 2))), 1e3 * float(err.max()),
                       1e3 * sph_rms, n, spread)


def tip_positions(T_tracking_tracker: np.ndarray, p_tracker_tip: np.ndarray) -> np.ndarray:
    """(n,4,4), (3,) -> tip positions (n,3) in the tracking frame."""
    return np.einsum("nij,j->ni", T_tracking_tracker[:, :3, :3], p_tracker_tip) + T_tracking_tracker[:, :3, 3]


def detect_rests(t: np.ndarray, p: np.ndarray, min_duration_s: float = 0.5, radius_m: float = 0.001):
    """Stretches where the tip stays within radius_m of its running position for at least min_duration_s.

    t (n,), p (n,3). Returns a list of (i0, i1) index ranges (i1 exclusive): each is one probed point."""
    n = len(t)
    out = []
    i0 = 0
    while i0 < n:
        i1 = i0 + 1
        while i1 < n and np.linalg.norm(p[i1] - np.median(p[i0:i1], axis=0)) <= radius_m:
            i1 += 1
        if t[i1 - 1] - t[i0] >= min_duration_s:
            out.append((i0, i1))
            i0 = i1
        else:
            i0 += 1
    return out
