"""The bridged pose of a frame being checked: the init registration starts ICP from beside its prior.

Between trusted frames the poses are interpolated (a prior the stream doubts, a jump or a hold, gets a
guess of its own). Beyond the last (or before the first) trusted frame an interpolation only holds
that frame's pose, however far the camera has moved since; there the tracker's relative motion from
the nearest trusted frame is carried instead: the correction that frame got (its pose times its prior's
inverse) applied to the frame's own prior. Inside a segment whose bias the depth could not confirm,
each frame repaired is the nearest trusted one for the next, so its correction carries the bias.
"""
from __future__ import annotations

import numpy as np

from scanmap import geometry


def bridge_pose(t_trusted: np.ndarray, T_trusted: np.ndarray, P_trusted: np.ndarray, t: float,
                P: np.ndarray | None) -> np.ndarray:
    """The bridged pose (4, 4) of a frame at time t (s) with the tracker prior P (4, 4; None: no tracker
    pose), from the trusted frames at times t_trusted (n,), their current poses T_trusted (n, 4, 4) and
    their priors P_trusted (n, 4, 4): interpolated between the trusted frames around t, else (t outside
    their span) the nearest one's correction T P_trusted^-1 applied to P; without P the nearest pose."""
    t_trusted = np.asarray(t_trusted, float)
    if len(t_trusted) == 0:
        raise ValueError("bridge_pose needs at least one trusted frame")
    inside = t_trusted.min() < t < t_trusted.max()
    if inside or P is None:
        return geometry.interpolate_poses(t_trusted, T_trusted, np.array([t]))[0]
    j = int(np.argmin(np.abs(t_trusted - t)))
    return T_trusted[j] @ geometry.invert(P_trusted[j]) @ P
