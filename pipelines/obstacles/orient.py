"""The frame of a piece's faces from its normals: a tipped crate's box.

A box turned about a random axis and resting on a corner (a tipped crate) shows two or three of its
faces. Its gravity-aligned box holds 1.5-2 times its volume, and the oriented boxes fitted to its
points alone do no better: the principal axes of a partly seen box are not its edges, and the
minimal box of its convex hull follows the noise of the hull. Its faces' normals cluster on three
orthogonal directions, and those are its edges. The frame is found by voting: the direction most
normals lie within `tol_deg` of (sign aside), then the one perpendicular to it that most of the rest
agree with; each refined to the mean of its normals and the three made orthonormal.
"""
from __future__ import annotations

import functools

import numpy as np

_SPHERE = 600           # candidate directions over the half sphere
_CIRCLE = 360           # candidate second axes round the first (every 0.5 deg of the half turn)
_MAX_NORMALS = 800      # normals voting at most (an even subsample)


@functools.lru_cache(maxsize=2)
def _half_sphere(k: int) -> np.ndarray:
    """(k, 3) unit directions spread evenly over the half sphere z >= 0 (Fibonacci lattice)."""
    i = np.arange(k) + 0.5
    z = i / k
    phi = np.pi * (1 + 5 ** 0.5) * i
    r = np.sqrt(1 - z * z)
    return np.c_[r * np.cos(phi), r * np.sin(phi), z]


def _refine(n: np.ndarray, d: np.ndarray, cos_tol: float) -> np.ndarray:
    """The mean of the normals n (m, 3) within the cone of d (3,) (sign aside), as a unit vector."""
    dots = n @ d
    near = np.abs(dots) >= cos_tol
    if not near.any():
        return d
    m = (n[near] * np.sign(dots[near])[:, None]).sum(axis=0)
    return m / np.linalg.norm(m)


def face_frame(n: np.ndarray, tol_deg: float = 10.0, min_share: float = 0.6) -> np.ndarray | None:
    """(3, 3) rotation whose columns are the three face directions of the normals n (m, 3), or None
    where fewer than min_share of the normals lie within tol_deg of one of them (not a box)."""
    n = np.asarray(n, float)
    n = n[np.linalg.norm(n, axis=1) > 0.5]
    if len(n) < 30:
        return None
    if len(n) > _MAX_NORMALS:
        n = n[np.linspace(0, len(n) - 1, _MAX_NORMALS).astype(np.int64)]
    n = n / np.linalg.norm(n, axis=1, keepdims=True)
    c = np.cos(np.radians(tol_deg))
    cand = _half_sphere(_SPHERE)
    d1 = _refine(n, cand[int(np.argmax((np.abs(n @ cand.T) >= c).sum(axis=0)))], c)
    # second axis: round d1, voted by the normals not on d1's faces
    a = np.cross(d1, [1.0, 0.0, 0.0] if abs(d1[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(d1, a)
    t = np.linspace(0, np.pi, _CIRCLE, endpoint=False)
    circle = np.outer(np.cos(t), a) + np.outer(np.sin(t), b)
    rest = n[np.abs(n @ d1) < c]
    if len(rest) < 10:
        return None
    d2 = circle[int(np.argmax((np.abs(rest @ circle.T) >= c).sum(axis=0)))]
    d2 = _refine(rest, d2, c)
    d2 -= (d2 @ d1) * d1
    d2 /= np.linalg.norm(d2)
    # the nearest rotation to the refined axes (the third refined too, then made orthonormal)
    d3 = _refine(n, np.cross(d1, d2), c)
    u, _, vt = np.linalg.svd(np.c_[d1, d2, d3])
    R = u @ vt
    if np.linalg.det(R) < 0:
        R[:, 2] *= -1
    if np.mean(np.abs(n @ R).max(axis=1) >= c) < min_share:
        return None
    return R


def box_in_frame(p: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T (4, 4), size (3,)) of the tightest box with rotation R (3, 3) round the points p (n, 3)."""
    q = p @ R
    lo, hi = q.min(axis=0), q.max(axis=0)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, R @ (0.5 * (lo + hi))
    return T, hi - lo
