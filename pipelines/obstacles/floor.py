"""The floor: the lowest large plane level with "up"."""
from __future__ import annotations

import numpy as np

from scanmap.config import ObstaclesConfig
from scanmap.errors import ScanmapError, warn


def basis_from_up(up: np.ndarray) -> np.ndarray:
    """Rotation (3, 3) whose z is `up` and whose x is the map's x projected onto the floor (pictures
    stay readable)."""
    up = up / np.linalg.norm(up)
    helper = np.array([1.0, 0, 0]) if abs(up[0]) < 0.9 else np.array([0, 1.0, 0])
    x = helper - (helper @ up) * up
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(up, x), up])


def ransac_plane(points: np.ndarray, distance: float, seed: int = 0, max_points: int = 30000):
    """RANSAC plane (Open3D) on at most max_points random points; inliers are then taken from all
    points. Returns (normal (3,), d, inlier indices)."""
    import open3d as o3d

    sub = points
    if len(points) > max_points:
        sub = points[np.random.default_rng(seed).choice(len(points), max_points, replace=False)]
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(sub))
    (a, b, c, d), _ = pc.segment_plane(distance, 3, 500)
    n = np.array([a, b, c])
    return n, float(d), np.flatnonzero(np.abs(points @ n + d) <= distance)


def find_floor(points: np.ndarray, up_hint: np.ndarray, cfg: ObstaclesConfig, seed: int = 0):
    """RANSAC floor plane. Returns (normal (3,) pointing up, offset d: n.x + d = 0, inlier mask (n,))."""
    import open3d as o3d

    up_hint = np.asarray(up_hint, float) / np.linalg.norm(up_hint)
    o3d.utility.random.seed(seed)
    remaining = np.arange(len(points))
    best = None
    cos_max = np.cos(np.radians(45.0))
    for _ in range(6):
        if len(remaining) < 100:
            break
        n, d, inl = ransac_plane(points[remaining], cfg.floor_distance, seed)
        if n @ up_hint < 0:
            n, d = -n, -d
        if n @ up_hint >= cos_max:
            # of the horizontal candidates, the floor is the lowest large one
            if best is None or len(inl) > 0.3 * best[2]:
                h = points @ n + d
                if best is None or np.median(h) > np.median(points @ best[0] + best[1]) - 1e-9:
                    best = (n, d, len(inl))
        remaining = np.delete(remaining, inl)
    if best is None:
        raise ScanmapError("no floor plane found (no large plane within 45 degrees of the cameras' up direction)")
    n, d, _ = best
    n2, d2 = refine_plane(points, n, d, cfg.floor_distance)
    tilt = np.degrees(np.arccos(np.clip(n2 @ up_hint, -1, 1)))
    if tilt > cfg.floor_max_tilt_deg:
        warn(f"floor normal is {tilt:.1f} deg from the cameras' up direction")
    return n2, float(d2), np.abs(points @ n2 + d2) <= cfg.floor_distance


def refine_plane(points: np.ndarray, n: np.ndarray, d: float, distance: float) -> tuple[np.ndarray, float]:
    """Least-squares plane of the points within `distance` of n.x + d = 0, normal on n's side."""
    sel = np.abs(points @ n + d) <= distance
    c = points[sel].mean(axis=0)
    _, _, vt = np.linalg.svd(points[sel] - c, full_matrices=False)
    n2 = vt[2] if vt[2] @ n > 0 else -vt[2]
    return n2, float(-n2 @ c)
