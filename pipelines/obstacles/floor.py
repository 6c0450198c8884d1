"""The floor: the lowest large plane that is level with gravity.

Gravity is the tracking frame's z where that frame is known to be z-up ([obstacles] gravity_frames:
Lighthouse, OpenVR z-up, the mocap of TUM, the simulator); otherwise the cameras' mean up is a weak
hint only (a hand-held camera is turned: on the TUM desk its mean up is 42 deg off). Candidates are
RANSAC planes (inlier band floor_band: a far floor is centimetres thick in a real map) through the
points whose normals face up or down (walls and monitors never enter),
level within floor_max_tilt_deg (45 deg around a weak hint); of the large ones (floor_min_area_m2
and a quarter of the largest) the lowest is the floor, so a desk top never is, unless more than
floor_max_below of the map lies below it (a table top seen without the floor). None fits: a warning
and no floor.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scanmap.config import ObstaclesConfig
from scanmap.errors import ScanmapError, warn

from . import stable


@dataclass
class Floor:
    normal: np.ndarray   # (3,) unit, up
    offset: float        # n.x + offset = 0
    inliers: np.ndarray  # (n,) bool: map points on the floor
    clearance: float     # points up to this high above it belong to it (m)


def basis_from_up(up: np.ndarray) -> np.ndarray:
    """Rotation (3, 3) whose z is `up` and whose x is the map's x projected onto the floor (pictures
    stay readable)."""
    up = up / np.linalg.norm(up)
    helper = np.array([1.0, 0, 0]) if abs(up[0]) < 0.9 else np.array([0, 1.0, 0])
    x = helper - (helper @ up) * up
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(up, x), up])


def ransac_plane(points: np.ndarray, distance: float, seed: int = 0, max_points: int = 10000,
                 iterations: int = 500, hashes: np.ndarray | None = None, max_normal_z: float = 1.0):
    """RANSAC plane on at most max_points of the points (n, 3); inliers are then taken from all
    points. The sample and the triples are drawn by the hash of each point's cell (stable.py;
    hashes (n,) uint64 where the caller has them, seed salts them): a second session's map of the
    same cell draws the same ones. max_normal_z < 1: only planes whose unit normal's |z| is at most
    that (vertical planes: walls). Returns (normal (3,), d, inlier indices)."""
    h = stable.point_hashes(points) if hashes is None else hashes
    sel = stable.subset(h, max_points, seed)
    n, d = _best_plane(np.asarray(points[sel], float), h[sel], distance, iterations, seed, max_normal_z)
    return n, float(d), np.flatnonzero(np.abs(points @ n + d) <= distance)


def _best_plane(sub: np.ndarray, h: np.ndarray, distance: float, iterations: int, seed: int = 0,
                max_normal_z: float = 1.0) -> tuple[np.ndarray, float]:
    """The plane through 3 of the points sub (k, 3) (cell hashes h (k,)) with the most within
    `distance`, over `iterations` triples drawn by hash: numpy, so the same input gives the same
    plane (Open3D's threaded segment_plane did not, even seeded, and the obstacles differed from run
    to run). The planes are scored preemptively (Nister 2005): all on 1000 of the points, the 50 best
    on all of them; the best plane of a cell is far ahead on any thousand points, and scoring costs a
    fifth."""
    idx = stable.draws(h, 3 * iterations, seed).reshape(-1, 3)
    idx = idx[np.all(idx >= 0, axis=1)]
    tri = sub[idx]
    nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(nrm, axis=1)
    ok = norm > 1e-12
    ok[ok] = np.abs(nrm[ok, 2]) <= max_normal_z * norm[ok]
    if not ok.any():
        raise ScanmapError(f"no plane through {len(sub)} points (all collinear, or none steep enough)")
    nrm = nrm[ok] / norm[ok, None]
    d = -np.einsum("ij,ij->i", nrm, tri[ok, 0])
    # preemptive scoring: every plane on a first share of the points, the best tenth on all
    keep = np.arange(len(nrm))
    if len(sub) > 4 * _PREEMPT_POINTS and len(nrm) > 4 * _PREEMPT_KEEP:
        first = _inliers(sub[stable.subset(h, _PREEMPT_POINTS, seed + 1)], nrm, d, distance)
        keep = np.sort(np.argsort(-first, kind="stable")[:_PREEMPT_KEEP])
    counts = _inliers(sub, nrm[keep], d[keep], distance)
    best = int(keep[np.argmax(counts)])
    return nrm[best], float(d[best])


_PREEMPT_POINTS, _PREEMPT_KEEP = 1000, 50


def _inliers(sub: np.ndarray, nrm: np.ndarray, d: np.ndarray, distance: float) -> np.ndarray:
    """(m,) points of sub (k, 3) within distance of each plane nrm (m, 3), d (m,)."""
    counts = np.zeros(len(nrm), int)
    for k in range(0, len(nrm), 64):     # (64, k) distances at a time: bounded memory
        counts[k:k + 64] = (np.abs(sub @ nrm[k:k + 64].T + d[k:k + 64]) <= distance).sum(axis=0)
    return counts


PLANE_ITERATIONS = 20     # refine_plane's refits to its own band at most (they stop where the plane stays)


def refine_plane(points: np.ndarray, n: np.ndarray, d: float, distance: float, iterations: int = 1
                 ) -> tuple[np.ndarray, float]:
    """Least-squares plane of the points within `distance` of n.x + d = 0, normal on n's side; with
    iterations > 1, fitted again to the band about that plane until it stays (a fixed point: two
    RANSAC planes a little apart, as two sessions' draws give, end on the same plane)."""
    for _ in range(iterations):
        sel = np.abs(points @ n + d) <= distance
        if sel.sum() < 3:
            break
        n2, d2 = _ls_plane(points[sel], n)
        done = np.abs(n2 - n).max() < 1e-7 and abs(d2 - d) < 1e-7
        n, d = n2, d2
        if done:
            break
    return n, float(d)


def _ls_plane(q: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares plane (normal on n's side, d) of the points q (m, 3)."""
    c = q.mean(axis=0)
    _, _, vt = np.linalg.svd(q - c, full_matrices=False)
    n2 = vt[2] if vt[2] @ n > 0 else -vt[2]
    return n2, float(-n2 @ c)


def level_planes(points: np.ndarray, up: np.ndarray, max_tilt_deg: float, cfg: ObstaclesConfig,
                 seed: int = 0) -> list[tuple[np.ndarray, float, int]]:
    """RANSAC planes through points (n, 3), largest first, kept where level with `up` (3,) within
    max_tilt_deg: (normal (3,) up, d, inlier count) each."""
    remaining = np.arange(len(points))
    hashes = stable.point_hashes(points)
    out = []
    cos_max = np.cos(np.radians(max_tilt_deg))
    for _ in range(cfg.floor_planes):
        if len(remaining) < 100:
            break
        n, d, inl = ransac_plane(points[remaining], cfg.floor_band, seed, cfg.ransac_points,
                                 hashes=hashes[remaining])
        if len(inl) < 50:
            break
        if n @ up < 0:
            n, d = -n, -d
        if n @ up >= cos_max:
            n, d = refine_plane(points[remaining], n, d, cfg.floor_band, PLANE_ITERATIONS)
            out.append((n, d, len(inl)))
        remaining = np.delete(remaining, inl)
    return out


def find_floor(points: np.ndarray, normals: np.ndarray | None, up: np.ndarray, gravity: bool,
               cell_area: float, cfg: ObstaclesConfig) -> Floor | None:
    """The floor of points (n, 3) (normals (n, 3) optional), `up` (3,) being gravity (gravity=True)
    or a weak hint; cell_area (m2) is the area one map point stands for. None (warned) if none fits."""
    up = np.asarray(up, float) / np.linalg.norm(up)
    pick = np.ones(len(points), bool)
    if normals is not None:
        pick = np.abs(np.asarray(normals) @ up) >= np.cos(np.radians(cfg.floor_normal_deg))
    tilt = cfg.floor_max_tilt_deg if gravity else max(cfg.floor_max_tilt_deg, 45.0)
    planes = level_planes(points[pick], up, tilt, cfg)
    areas = np.array([k * cell_area for _, _, k in planes])
    large = [p for p, a in zip(planes, areas) if a >= cfg.floor_min_area_m2 and a >= 0.25 * areas.max()]
    if not large:
        what = "gravity (the tracking frame's z)" if gravity else "the cameras' mean up direction"
        warn(f"no floor: no plane of at least {cfg.floor_min_area_m2} m2 within {tilt:.0f} deg of level "
             f"with {what}; boxes reach down to the lowest points")
        return None
    # the lowest: the other planes' points lie above it
    p_pick = points[pick]
    n, d, _ = max(large, key=lambda p: np.median(p_pick @ p[0] + p[1]))
    below = float(np.mean(points @ n + d < -cfg.floor_below_depth))
    if below > cfg.floor_max_below:
        # a table top seen without the floor: its legs and the chairs stand below it
        warn(f"no floor: {100 * below:.1f} % of the map lies below the lowest level plane, which is "
             "therefore not the floor; boxes reach down to the lowest points")
        return None
    # a far floor's depth noise is centimetres (Kinect, ToF: ~1 % of range): what lies within the
    # floor's own spread cannot be told from it
    res = np.abs(p_pick @ n + d)
    spread = float(np.percentile(res[res <= cfg.floor_band], 90))
    clearance = max(cfg.floor_clearance, min(cfg.floor_max_clearance, spread))
    return Floor(n, float(d), np.abs(points @ n + d) <= max(cfg.floor_distance, clearance), clearance)
