"""Walls and fences: large vertical planes above the floor become thin boxes."""
from __future__ import annotations

import numpy as np

from scanmap.config import ObstaclesConfig
from scanmap.errors import ScanmapError
from scanmap.faults import runs

from . import stable
from .boxes import Box, yaw_pose
from .floor import PLANE_ITERATIONS, ransac_plane, refine_plane

_MAX_NORMAL_Z = float(np.sin(np.radians(10.0)))     # a wall stands within 10 deg of upright


def _longest_stretch(s: np.ndarray, gap: float) -> tuple[float, float]:
    """The longest 1D-connected stretch (lo, hi) of positions s (n,) with no gap over `gap`."""
    order = np.sort(s)
    gaps = np.flatnonzero(np.diff(order) > gap)
    lo = np.concatenate([[order[0]], order[gaps + 1]])
    hi = np.concatenate([order[gaps], [order[-1]]])
    j = int(np.argmax(hi - lo))
    return float(lo[j]), float(hi[j])


def find_walls(p_F: np.ndarray, cfg: ObstaclesConfig, seed: int = 0, n_F: np.ndarray | None = None) -> list[np.ndarray]:
    """Large vertical planes of points p_F (n, 3) (floor frame) -> indices into p_F, one array per wall.
    n_F (n, 3): the points' normals; a plane whose points do not face along its normal (facing_share)
    is no wall.

    The planes are sought on a subsample of at most wall_sample points (each try is then a pass
    over that, not over the map), drawn by the hash of each point's cell (stable.py: a second
    session draws the same); an accepted wall takes its points from all of them."""
    n_all = len(p_F)
    hashes = stable.point_hashes(p_F)
    remaining = np.arange(n_all)
    if 0 < cfg.wall_sample < n_all:
        remaining = stable.subset(hashes, cfg.wall_sample, seed + 2)
    min_points = cfg.wall_min_points * len(remaining) / max(n_all, 1)
    free = np.ones(n_all, bool)         # not in a wall, nor in a plane found not to be one
    walls = []
    for _ in range(3 * cfg.max_walls):
        if len(walls) >= cfg.max_walls or len(remaining) < min_points:
            break
        # vertical planes only: table tops and floor strips would use up the tries (3 x max_walls)
        # before a smaller wall came up, and whether one did differed from session to session
        try:
            n, d, inl = ransac_plane(p_F[remaining], cfg.wall_distance, seed, cfg.ransac_points,
                                      hashes=hashes[remaining], max_normal_z=_MAX_NORMAL_Z)
        except ScanmapError:     # no steep triple left
            break
        if len(inl) < min_points:
            break
        q, lo, hi, u = _wall_extent(p_F[remaining[inl]], n, cfg, None if n_F is None else n_F[remaining[inl]])
        if q is not None and n_F is not None and facing_share(n_F[remaining[inl]], n) < cfg.wall_min_facing:
            q = None
        if q is None:   # a table top, a box face, too short, a plane through a few parts (a pipe on posts) or edges (a shelf's front)
            free[remaining[inl]] = False
            remaining = np.delete(remaining, inl)
            continue
        # the least-squares plane of the wall's points: the plane through RANSAC's best three points
        # tilts with the noise of those three, and the wall's box with it (from session to session)
        n, d = refine_plane(q, n, d, cfg.wall_distance, PLANE_ITERATIONS)
        # the far face of a thick panel and points just off the plane belong to the same wall
        cand = np.flatnonzero(free)
        r = p_F[cand]
        along = r[:, :2] @ u
        grab = (np.abs(r @ n + d) <= cfg.wall_thickness) & (along >= lo) & (along <= hi) & \
               (r[:, 2] >= q[:, 2].min() - cfg.grid) & (r[:, 2] <= q[:, 2].max() + cfg.grid)
        walls.append(cand[grab])
        free[cand[grab]] = False
        remaining = remaining[free[remaining]]
    return walls


def _wall_extent(q: np.ndarray, n: np.ndarray, cfg: ObstaclesConfig, n_q: np.ndarray | None = None):
    """(the points q (m, 3) of a plane of normal n along its longest stretch, its ends lo, hi along
    the wall direction u (2,), u), or Nones if the plane is not level enough or too short for a wall.
    With the points' normals n_q (m, 3), the stretch is also the longest run of the wall's 10 cm
    columns whose points face along n (facing_stretch)."""
    if abs(n[2]) > _MAX_NORMAL_Z:   # a table top, a box face
        return None, 0.0, 0.0, None
    n_h = n[:2] / np.linalg.norm(n[:2])
    u = np.array([-n_h[1], n_h[0]])
    s = q[:, :2] @ u
    # the wall is the longest 1D-connected stretch along u (a plane fit also catches faces in line)
    lo, hi = _longest_stretch(s, 3 * cfg.grid)
    if n_q is not None and cfg.wall_min_facing > 0:
        lo, hi = facing_stretch(s, _faces(n_q, n), lo, hi, cfg.wall_min_facing)
    if hi - lo < cfg.wall_min_length:
        return None, 0.0, 0.0, None
    on = (s >= lo) & (s <= hi)
    if filled_share(s[on] - lo, q[on, 2], _FILL_CELL) < cfg.wall_min_fill:
        return None, 0.0, 0.0, None
    return q[on], lo, hi, u


_FILL_CELL = 0.1      # m: the cells of a wall's face its points must fill (a real wall seen in part, its map sparse: 5 cm cells left the real slice's walls 25-33 % filled, 10 cm 37-58 %)


def filled_share(s: np.ndarray, z: np.ndarray, cell: float) -> float:
    """The share of the cells (cell, m) of the rectangle spanned by positions s (n,) along a plane
    and heights z (n,) that hold a point. A fence seen from the cell fills most of its face (less the
    shadows of what stands in front); the vertical plane through a pipe and its two posts holds
    three lines of it, and its box would hold the whole rectangle under the pipe."""
    i = np.floor(s / cell).astype(np.int64)
    k = np.floor((z - z.min()) / cell).astype(np.int64)
    ni, nk = int(i.max()) + 1, int(k.max()) + 1
    return float(len(np.unique(i * nk + k))) / (ni * nk)


_MIN_BAD_COLUMNS = 3   # a wall breaks at 30 cm of columns that do not face (real slice at 12 mm: one or two such columns at a wall's end, or one behind a chair leg, are clutter before a real wall)


def facing_stretch(s: np.ndarray, facing: np.ndarray, lo: float, hi: float, min_share: float) -> tuple[float, float]:
    """The longest run (lo, hi) inside [lo, hi] of the 10 cm columns along a plane (positions s (n,))
    between runs of at least _MIN_BAD_COLUMNS columns in which fewer than min_share of the points face
    along its normal (facing (n,) bool). A machine's face in line with a shelf's front is one plane:
    the machine's columns face, the shelf's hold its boards' edges and tops (simulated cell 12476:
    1.0 in the machine's nine columns, 0.0-0.4 in the shelf's seven; a box over both held 0.1 m3 of
    free space above the shelf)."""
    on = (s >= lo) & (s <= hi)
    k = np.floor((s[on] - lo) / _FILL_CELL).astype(np.int64)
    nk = int(k.max()) + 1
    count = np.bincount(k, minlength=nk)
    bad = count * min_share > np.bincount(k, weights=facing[on], minlength=nk)
    for a, b in runs(bad):
        if b - a < _MIN_BAD_COLUMNS:
            bad[a:b] = False
    good = runs(~bad)
    if not good:
        return lo, lo
    a, b = max(good, key=lambda r: r[1] - r[0])    # the first of the longest, as argmax
    run = (k >= a) & (k < b)
    if not run.any():       # the longest run is a gap between two non-facing columns
        return lo, lo
    return float(s[on][run].min()), float(s[on][run].max())


def facing_share(n_wall: np.ndarray, n: np.ndarray) -> float:
    """The share of a plane's points (normals n_wall (m, 3)) whose normals lie within 60 deg of the
    plane's normal n (3,), either way. A wall is a surface: its map normals are its own (a thin panel
    seen from both sides: both ways). The plane through a shelf's front holds its boards' front edges
    and their tops and bottoms (normals up and down) and its posts' sides: a plane, not a surface,
    and its box would hold the open shelf between the boards."""
    if not len(n_wall):
        return 0.0
    return float(np.mean(_faces(n_wall, n)))


def _faces(n_wall: np.ndarray, n: np.ndarray) -> np.ndarray:
    """(m,) bool: the normals n_wall (m, 3) within 60 deg of n (3,), either way."""
    return np.abs(n_wall @ n) > 0.5


def wall_box(q: np.ndarray, members: np.ndarray) -> Box:
    """Thin gravity-aligned box of a wall's points q (m, 3) (floor frame): full extent along the wall
    and in height, but the thickness from the 2nd-98th percentile across it: a far wall's depth noise
    (cm) is symmetric about the surface, and min/max would push the box several cm into free space."""
    _, _, vt = np.linalg.svd(q[:, :2] - q[:, :2].mean(axis=0), full_matrices=False)
    yaw = float(np.arctan2(vt[0][1], vt[0][0]))
    R2 = yaw_pose(yaw, np.zeros(3))[:2, :2]
    uv = q[:, :2] @ R2
    lo = np.array([uv[:, 0].min(), np.percentile(uv[:, 1], 2), q[:, 2].min()])
    hi = np.array([uv[:, 0].max(), np.percentile(uv[:, 1], 98), q[:, 2].max()])
    mid = 0.5 * (lo + hi)
    return Box(yaw_pose(yaw, np.concatenate([R2 @ mid[:2], [mid[2]]])), hi - lo, "wall", members)
