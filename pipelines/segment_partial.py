"""A segment's switching bias corrected in the directions the depth constrains, the tracker kept in the others.

A segment after a loss or a step is corrected by its frames' ICP votes only when their pooled information
constrains every direction (pipelines.registration._confirm_segment). Where the cell holds one direction
weakly (a long wall and the floor, a few thin edges across it) the whole segment was left out, though its
votes agreed and cut their misfits with the trusted frames from 6-7 mm to 0.5 mm (seed 47255, 40 of 80
frames used: the pooled constraint 0.0009 under min_constraint 0.002). Here the votes are pooled and split
along the eigen-directions of their summed information (rotation scaled by the scene's depth, as
_direction_sigmas does for a single frame): strong directions (per-point eigenvalue at least `strong`)
take the votes' fused correction; weak ones keep the tracker's pose, but only where the votes do not ask
for a move there themselves (then the bias lies, at least in part, in a direction the depth sees badly,
and the tracker's pose there is the faulted one); a free direction (eigenvalue under `free`) leaves the
bias unobservable and nothing is decided. All functions work on twists (rotation vector, translation)
about one pivot, (6,) arrays, and (6, 6) information matrices about it.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from scanmap import geometry


def twist(C: np.ndarray, pivot: np.ndarray) -> np.ndarray:
    """(6,) rotation vector and translation of the world-frame correction C (4, 4) about `pivot` (3,)."""
    R = C[:3, :3]
    return np.r_[Rotation.from_matrix(R).as_rotvec(), R @ pivot + C[:3, 3] - pivot]


def from_twist(x: np.ndarray, pivot: np.ndarray) -> np.ndarray:
    """The world-frame correction (4, 4) of the twist x (6,) about `pivot` (3,) (inverse of twist)."""
    R = Rotation.from_rotvec(x[:3]).as_matrix()
    return geometry.make_T(R, x[3:] + pivot - R @ pivot)


def _scaled_eigen(H: np.ndarray, length: float):
    """Eigenvalues (6,) ascending and eigen-directions V (6, 6) (columns) of the information H with the
    rotation scaled by `length` (a turn of 1/length rad moves points 1 m), and that scaling S (6, 6)."""
    S = np.diag([1.0 / length] * 3 + [1.0] * 3)
    lam, V = np.linalg.eigh(S @ H @ S)
    return lam, V, S


def _in_directions(x: np.ndarray, V: np.ndarray, S: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """The part of the twist x (6,) along the scaled eigen-directions V[:, keep] (keep (6,) bool)."""
    y = V.T @ np.linalg.solve(S, x)
    return S @ (V @ np.where(keep, y, 0.0))


def _scaled_norm(x: np.ndarray, S: np.ndarray) -> float:
    """A twist's size in metres: translation and rotation times the scaling length, together."""
    return float(np.linalg.norm(np.linalg.solve(S, x)))


def _agreeing(parts: list[np.ndarray], S: np.ndarray, agree_m: float) -> list[int]:
    """Indices of the twists `parts` within agree_m (scaled, metres) of their medoid."""
    D = np.array([[_scaled_norm(a - b, S) for b in parts] for a in parts])
    k = int(np.argmin(np.median(D, axis=1)))
    return [j for j in range(len(parts)) if D[k, j] <= agree_m]


def constrained_correction(H: list[np.ndarray], x: list[np.ndarray], count: list[int], length: float,
                           strong: float, free: float, agree_m: float, weak_move_m: float,
                           min_votes: int) -> dict:
    """Fuse the votes (information H[k] (6, 6) and correction twist x[k] (6,) of each, about one pivot,
    from count[k] correspondences) in the directions their pooled information constrains.

    Returns "x": the correction twist (6,) (zero along the weak directions), or None with "why";
    "votes" (indices of the agreeing votes), "strong" (directions corrected, of 6), "constraint" (smallest
    per-point eigenvalue of the pooled information) and "weak_move_mm" (what the fused votes ask for
    along the weak directions). Refused: fewer than min_votes agreeing votes (their strong parts within
    agree_m of the medoid's), a direction whose per-point eigenvalue is under `free` (no correction can be
    verified there), no strong direction, or a fused move along the weak directions above weak_move_m
    (the fault lies there, where the tracker's pose cannot be kept)."""
    Hs, n = sum(H), max(sum(count), 1)
    lam, V, S = _scaled_eigen(Hs, length)
    per = lam / n
    out = {"x": None, "votes": [], "strong": int(np.sum(per >= strong)), "constraint": float(per[0]),
           "weak_move_mm": np.nan, "why": ""}
    if per[0] < free:
        out["why"] = f"a direction the geometry leaves free (constraint {per[0]:.4f} < {free})"
        return out
    keep = per >= strong
    if not keep.any():
        out["why"] = f"no direction constrained (largest {per[-1]:.4f} < {strong})"
        return out
    agree = _agreeing([_in_directions(xk, V, S, keep) for xk in x], S, agree_m)
    out["votes"] = agree
    if len(agree) < min_votes:
        out["why"] = f"{len(agree)} votes agree in the constrained directions (need {min_votes})"
        return out
    Ha = sum(H[k] for k in agree)
    fused = np.linalg.lstsq(Ha, np.sum([H[k] @ x[k] for k in agree], axis=0), rcond=None)[0]
    part = _in_directions(fused, V, S, keep)
    out["weak_move_mm"] = 1000 * _scaled_norm(fused - part, S)
    if out["weak_move_mm"] > 1000 * weak_move_m:
        out["why"] = (f"the votes move it {out['weak_move_mm']:.1f} mm along the weakly constrained "
                      "directions: the tracker's pose there is the faulted one")
        return out
    out["x"] = part
    return out
