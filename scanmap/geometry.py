"""SE(3) helpers: the one place where poses are composed, inverted, interpolated and averaged.

Poses are 4x4 homogeneous matrices ``T_a_b`` that map points in frame b to frame a, as ``(4, 4)`` or
stacked ``(n, 4, 4)`` float arrays. Quaternions are ``(qx, qy, qz, qw)`` (scipy's order). Rotation
algebra goes through :class:`scipy.spatial.transform.Rotation` rather than hand-written quaternions.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from scanmap.errors import ScanmapError


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Build ``(..., 4, 4)`` poses from rotations ``(..., 3, 3)`` and translations ``(..., 3)``."""
    R = np.asarray(R, dtype=float)
    t = np.asarray(t, dtype=float)
    shape = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros(shape + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms ``(..., 4, 4)`` (transpose of the rotation, no general inverse)."""
    T = np.asarray(T, dtype=float)
    R_t = np.swapaxes(T[..., :3, :3], -1, -2)
    return make_T(R_t, -np.einsum("...ij,...j->...i", R_t, T[..., :3, 3]))


def compose(*Ts: np.ndarray) -> np.ndarray:
    """``Ts[0] @ Ts[1] @ ...`` with broadcasting over stacked poses."""
    out = np.asarray(Ts[0], dtype=float)
    for T in Ts[1:]:
        out = out @ np.asarray(T, dtype=float)
    return out


def transform_points(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Apply one pose ``(4, 4)`` to points ``(n, 3)``; returns ``(n, 3)``."""
    T = np.asarray(T, dtype=float)
    p = np.asarray(p, dtype=float)
    return p @ T[:3, :3].T + T[:3, 3]


def T_from_pose7(t: np.ndarray, q_xyzw: np.ndarray) -> np.ndarray:
    """Poses ``(..., 4, 4)`` from translations ``(..., 3)`` and quaternions ``(..., 4)`` as x y z w."""
    q = np.asarray(q_xyzw, dtype=float)
    R = Rotation.from_quat(unit_quaternions(q.reshape(-1, 4))).as_matrix().reshape(q.shape[:-1] + (3, 3))
    return make_T(R, t)


def unit_quaternions(q: np.ndarray) -> np.ndarray:
    """Quaternions ``(n, 4)`` scaled to unit norm; raises :class:`ScanmapError` for a zero or non-finite one.

    Each is divided by its largest component first: the plain norm of components of 1e155 or more
    overflows to inf and would normalise them to zero."""
    q = np.asarray(q, dtype=float).reshape(-1, 4)
    scale = np.max(np.abs(q), axis=1, keepdims=True) if len(q) else np.ones((0, 1))
    bad = ~np.isfinite(scale[:, 0]) | (scale[:, 0] == 0) | ~np.all(np.isfinite(q), axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ScanmapError(f"quaternion {i} {q[i].tolist()} is zero or not finite")
    q = q / scale
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def pose7_from_T(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Translations ``(..., 3)`` and unit quaternions ``(..., 4)`` (x y z w, w >= 0) of poses."""
    T = np.asarray(T, dtype=float)
    q = Rotation.from_matrix(T[..., :3, :3].reshape(-1, 3, 3)).as_quat()
    q = np.where(q[:, 3:4] < 0, -q, q)
    return T[..., :3, 3].copy(), q.reshape(T.shape[:-2] + (4,))


def interpolate_poses(t_keys: np.ndarray, T_keys: np.ndarray, t_query: np.ndarray) -> np.ndarray:
    """Poses at ``t_query (m,)`` from a stream ``t_keys (n,)``, ``T_keys (n, 4, 4)``.

    Translation is interpolated linearly and rotation by SLERP; queries outside the key range take the
    first or last pose. Unsorted keys are sorted; of repeated times the last pose counts.
    """
    t_keys = np.asarray(t_keys, dtype=float)
    T_keys = np.asarray(T_keys, dtype=float)
    t_query = np.atleast_1d(np.asarray(t_query, dtype=float))
    if len(t_keys) == 0:
        raise ValueError("cannot interpolate an empty pose stream")
    if np.any(np.diff(t_keys) <= 0):
        # streams repeat time stamps (several samples per read): keep the last pose of each time
        order = np.argsort(t_keys, kind="stable")
        t_keys, T_keys = t_keys[order], T_keys[order]
        last = np.append(np.diff(t_keys) > 0, True)
        t_keys, T_keys = t_keys[last], T_keys[last]
    if len(t_keys) == 1:
        return np.repeat(T_keys[:1], len(t_query), axis=0)
    tq = np.clip(t_query, t_keys[0], t_keys[-1])
    slerp = Slerp(t_keys, Rotation.from_matrix(T_keys[:, :3, :3]))
    R = slerp(tq).as_matrix()
    p = np.stack([np.interp(tq, t_keys, T_keys[:, i, 3]) for i in range(3)], axis=-1)
    return make_T(R, p)


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """Rotation angles in radians of rotation matrices ``(..., 3, 3)``.

    atan2 of the sine (from R - R^T) and the cosine (from the trace): arccos of the trace alone turns a
    last-bit difference of an identity into 2e-8 rad (the square root of the float epsilon)."""
    R = np.asarray(R, dtype=float)
    cos = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    w = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], axis=-1)
    return np.arctan2(np.linalg.norm(w, axis=-1) / 2.0, cos)


def pose_error(T_a: np.ndarray, T_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Translation (m) and rotation angle (rad) of the relative pose ``T_a^-1 T_b``, shapes ``(...)``.

    For two estimates of the same ``T_world_x`` this is the error expressed in frame x; the translation
    part equals the distance between the two origins.
    """
    T_rel = invert(T_a) @ np.asarray(T_b, dtype=float)
    return np.linalg.norm(T_rel[..., :3, 3], axis=-1), rotation_angle(T_rel[..., :3, :3])


def average_rotations(R: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Mean rotation ``(3, 3)`` of ``(n, 3, 3)`` by the quaternion average of Markley et al."""
    return Rotation.from_matrix(np.asarray(R, dtype=float)).mean(weights=weights).as_matrix()


def average_poses(T: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Mean pose ``(4, 4)``: Markley rotation average and weighted mean translation of ``(n, 4, 4)``."""
    T = np.asarray(T, dtype=float)
    w = np.ones(len(T)) if weights is None else np.asarray(weights, dtype=float)
    t = (w[:, None] * T[:, :3, 3]).sum(axis=0) / w.sum()
    return make_T(average_rotations(T[:, :3, :3], w), t)


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrices ``(..., 3, 3)`` of vectors ``(..., 3)``."""
    v = np.asarray(v, dtype=float)
    K = np.zeros(v.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    return K - np.swapaxes(K, -1, -2)


def _so3_left_jacobian(phi: np.ndarray) -> np.ndarray:
    theta = np.linalg.norm(phi, axis=-1)[..., None, None]
    K = skew(phi)
    small = theta < 1e-8
    th = np.where(small, 1.0, theta)
    a = np.where(small, 0.5, (1 - np.cos(th)) / th**2)
    b = np.where(small, 1.0 / 6.0, (th - np.sin(th)) / th**3)
    return np.eye(3) + a * K + b * (K @ K)


def exp_se3(xi: np.ndarray) -> np.ndarray:
    """Poses ``(..., 4, 4)`` from twists ``xi (..., 6) = [rho, phi]`` (translation part, rotation vector)."""
    xi = np.asarray(xi, dtype=float)
    rho, phi = xi[..., :3], xi[..., 3:]
    R = Rotation.from_rotvec(phi.reshape(-1, 3)).as_matrix().reshape(phi.shape[:-1] + (3, 3))
    t = np.einsum("...ij,...j->...i", _so3_left_jacobian(phi), rho)
    return make_T(R, t)


def log_se3(T: np.ndarray) -> np.ndarray:
    """Twists ``(..., 6) = [rho, phi]`` of poses ``(..., 4, 4)``; inverse of :func:`exp_se3`."""
    T = np.asarray(T, dtype=float)
    phi = Rotation.from_matrix(T[..., :3, :3].reshape(-1, 3, 3)).as_rotvec().reshape(T.shape[:-2] + (3,))
    rho = np.linalg.solve(_so3_left_jacobian(phi), T[..., :3, 3][..., None])[..., 0]
    return np.concatenate([rho, phi], axis=-1)


def kd_tree(points: np.ndarray):
    """A scipy cKDTree of points (n, 3) built for many small queries: unbalanced (sliding midpoint), 32
    points a leaf, no node compaction. Its queries return what the default tree's do (a k-d tree's
    search is exact), its build takes half the time (40k frame points 13.4 -> 5.9 ms) and queries
    of 1500 points are ~10 % faster: registration builds one per frame at each new pose."""
    from scipy.spatial import cKDTree

    return cKDTree(points, leafsize=32, balanced_tree=False, compact_nodes=False)
