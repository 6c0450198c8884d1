"""Slow drift along a stretch of trusted frames, checked against trusted frames outside it (issues 11 and 20).

A stretch is a run of trusted frames whose poses all come from one estimate that was checked only near
its start: a segment moved by one correction fused from its first frames, or the frames of an unreturned
step of the camera's own tracker whose offset the stream measured at its edge (pipelines.poses with a
reference). If that estimate is off by a small turn, or the tracker creeps, the error grows along the
stretch (seed 39400 with the reference: a 0.13 deg change of the camera tracker's own frame, removed as a
translation, 0.6 -> 3.0 mm over 5 s). Frames of the stretch are checked against their nearest trusted
frames, which are the stretch's own frames moved alike, so the growth is invisible there. Here frames
spread along the stretch are registered to trusted frames outside it that see the same surfaces, and a
low-order model of the correction in time, twist(tau) = (w + tau b_w, tau b_t) about the stretch's first camera
position (tau 0 at its first frame, 1 at its last: a constant turn about the start and a drift linear in
time; nothing at the start, which the stretch's own check held), is fitted to their ICP corrections
weighted by their information. Each check's covariance is
ICP's own (its residuals over the information matrix, `correlated` points per independent residual)
plus a floor `sigma_m` for the tracker's noise and ICP's error beyond its residuals; the model has a
prior of `prior_m` (the tracker's pose is right within it) that keeps the tracker's pose in the
directions the geometry leaves free. The model is applied only when it is significant against those
uncertainties (chi-square of the fit at `alpha`) and moves some checked frame by at least `min_move_m`
(less is within the tracker's noise); the caller also checks that it cuts the misfits. Twists are
(rotation vector, translation) (6,) about a pivot, information matrices (6, 6) about the same pivot.
"""
from __future__ import annotations

import numpy as np
from scipy.stats import chi2

from scanmap.geometry import skew


def stretches(eligible: np.ndarray, trusted: np.ndarray, segment: np.ndarray, min_frames: int) -> list[np.ndarray]:
    """Runs (frame indices, increasing) of trusted frames that are `eligible` (m,) bool, in one `segment`
    (m,) int, not interrupted by a trusted frame that is not eligible; runs of at least min_frames."""
    out, run = [], []
    for i in np.flatnonzero(trusted):
        if eligible[i] and (not run or segment[run[-1]] == segment[i]):
            run.append(int(i))
            continue
        if len(run) >= min_frames:
            out.append(np.array(run, int))
        run = [int(i)] if eligible[i] else []
    if len(run) >= min_frames:
        out.append(np.array(run, int))
    return out


def spread(members: np.ndarray, n: int) -> np.ndarray:
    """Up to n frames of members spread evenly over it, its last frame included, its first left out (the
    start is what the stretch's own check held)."""
    rest = members[1:]
    if len(rest) <= n:
        return rest
    return rest[np.unique(np.linspace(len(rest) - 1, 0, n).round().astype(int))]


def _to_pivot(q: np.ndarray, P: np.ndarray) -> np.ndarray:
    """B (6, 6): a small twist about q as the same correction about P (x_P = B x_q)."""
    B = np.eye(6)
    B[3:, :3] = -skew(P - q)     # t_P = t_q + w x (P - q) = t_q - [P - q]x w
    return B


def check_weight(H: np.ndarray, s2: float, q: np.ndarray, P: np.ndarray, length: float, sigma_m: float) -> np.ndarray:
    """Information (6, 6) about P of one frame's ICP correction: its point-to-plane information H about q
    (per-point residual variance times correlated points: s2) with a floor sigma_m (rotation sigma_m /
    length) added to its covariance: inv(s2 inv(H) + F), written without inverting H (Woodbury), which
    a direction the geometry leaves free makes singular."""
    Fi = np.diag([(length / sigma_m) ** 2] * 3 + [1.0 / sigma_m ** 2] * 3)
    W_q = Fi - Fi @ np.linalg.solve(H / max(s2, 1e-18) + Fi, Fi)
    Bi = np.linalg.inv(_to_pivot(q, P))
    return Bi.T @ (0.5 * (W_q + W_q.T)) @ Bi


def _design(tau: float) -> np.ndarray:
    """(6, 9) the model's twist at time tau from its parameters: a turn about the start (3,) and a
    twist per stretch (6,), tau times it; the start itself is not moved (the stretch's own check held it)."""
    A = np.zeros((6, 9))
    A[:3, :3] = np.eye(3)
    A[:, 3:] = tau * np.eye(6)
    return A


def fit_drift(twists: np.ndarray, weights: np.ndarray, tau: np.ndarray, length: float, prior_m: float,
              alpha: float) -> dict:
    """The model twist(tau) = (w + tau b_w, tau b_t) fitted to the checks' corrections twists (k, 6) with
    their information weights (k, 6, 6) (check_weight) at times tau (k,) along the stretch, with a prior
    of prior_m (rotation prior_m / length) on its parameters: theta (9,) = (w, b), the chi-square of the
    fit against no correction and its threshold at alpha (9 degrees of freedom), both after the weights
    are scaled by the checks' scatter about the model where that exceeds what the weights expect (the
    unit-weight variance: a floor set too low, a trusted frame checked against that is itself off)."""
    N, g, r0 = np.zeros((9, 9)), np.zeros(9), 0.0
    for x, W, s in zip(twists, weights, tau):
        A = _design(s)
        N += A.T @ W @ A
        g += A.T @ W @ x
        r0 += x @ W @ x
    L = np.diag([(length / prior_m) ** 2] * 3 + [(length / prior_m) ** 2] * 3 + [1.0 / prior_m ** 2] * 3)
    theta = np.linalg.solve(N + L, g)
    dof = max(6 * len(twists) - 9, 1)
    scale = max(1.0, (r0 - g @ theta) / dof)
    stat = float(g @ theta / scale)
    level = float(chi2.ppf(1.0 - alpha, 9))
    return {"theta": theta, "chi2": stat, "chi2_level": level, "scatter": float(scale), "significant": bool(stat >= level)}


def moves(theta: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """(n, 6) the model's twists (fit_drift) at times tau (n,)."""
    return np.array([_design(s) @ theta for s in np.asarray(tau, float)]).reshape(-1, 6)


def move_sizes(x: np.ndarray, P: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """(n,) metres the twists x (n, 6) about P move the camera positions (n, 3) (small-angle)."""
    return np.linalg.norm(np.cross(x[:, :3], positions - P) + x[:, 3:], axis=1)
