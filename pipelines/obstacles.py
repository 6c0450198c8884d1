"""Obstacles from the fused map: the floor as a plane, everything occupied above it as a few tight,
conservative boxes.

1. Floor: RANSAC planes (Open3D); the floor is the largest one whose normal is close to "up" (the
   mean of the cameras' up axes, since a hand-held ToF camera is held roughly upright).
2. Walls and fences: large vertical planes above the floor become thin boxes.
3. The rest is clustered on an occupancy grid (26-connected); small clusters are noise.
4. Each cluster is cut along the height where its horizontal footprint changes (a table's top from
   its legs), each cut re-clustered (the legs fall apart), each piece cut again at the height that
   most shrinks the boxes of what falls apart, and each piece gets a gravity-aligned box with the yaw
   of its faces' normals or of its minimum-area rectangle (after a sparse fringe of stray points is
   trimmed), or an oriented box where that is much smaller.
5. Every box is inflated by a margin (half a voxel + the registration error + extra + a pixel's
   footprint at the range it was seen from) and boxes that
   stand on the floor are extended down to it (the points close to the floor were taken as floor).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from scanmap.config import ObstaclesConfig
from scanmap.errors import ScanmapError, warn
from scanmap.geometry import make_T
from scanmap.obstacles import Box, ObstacleScene, Plane
from scanmap.safeio import check_alloc


@dataclass
class ObstacleResult:
    scene: ObstacleScene
    T_world_floor: np.ndarray          # floor frame: z up along the floor normal
    margin: float
    point_labels: np.ndarray           # (n,) int: -2 floor, -1 noise/below, >= 0 index of the box covering it
    stats: dict = field(default_factory=dict)


def _basis_from_up(up: np.ndarray) -> np.ndarray:
    """Rotation whose z is `up` and whose x is the map's x projected onto the floor (pictures stay readable)."""
    up = up / np.linalg.norm(up)
    helper = np.array([1.0, 0, 0]) if abs(up[0]) < 0.9 else np.array([0, 1.0, 0])
    x = helper - (helper @ up) * up
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(up, x), up])


def _ransac_plane(points: np.ndarray, distance: float, seed: int = 0, max_points: int = 30000):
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
        n, d, inl = _ransac_plane(points[remaining], cfg.floor_distance, seed)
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
    # refine on all points within the inlier distance (least squares)
    h = points @ n + d
    sel = np.abs(h) <= cfg.floor_distance
    c = points[sel].mean(axis=0)
    _, _, vt = np.linalg.svd(points[sel] - c, full_matrices=False)
    n2 = vt[2] if vt[2] @ n > 0 else -vt[2]
    d2 = -n2 @ c
    tilt = np.degrees(np.arccos(np.clip(n2 @ up_hint, -1, 1)))
    if tilt > cfg.floor_max_tilt_deg:
        warn(f"floor normal is {tilt:.1f} deg from the cameras' up direction")
    return n2, float(d2), np.abs(points @ n2 + d2) <= cfg.floor_distance


def _min_area_yaw(xy: np.ndarray) -> float:
    import cv2

    if len(xy) < 3:
        return 0.0
    (_, _), (_, _), ang = cv2.minAreaRect(xy.astype(np.float32))
    return float(np.radians(ang))


def _normal_yaw(n_F: np.ndarray | None) -> tuple[float, float] | None:
    """Dominant face direction (mod 90 deg) of horizontal-facing normals and its strength (0..1: the
    length of the mean of exp(4i yaw)), or None if there is none."""
    if n_F is None or len(n_F) < 10:
        return None
    side = np.abs(n_F[:, 2]) < 0.5
    if side.sum() < 10:
        return None
    th = np.arctan2(n_F[side, 1], n_F[side, 0])
    z = np.exp(4j * th).mean()
    if abs(z) < 0.3:  # no dominant direction (a cylinder)
        return None
    return float(np.angle(z) / 4), float(abs(z))


def _rect(p_F: np.ndarray, yaw: float):
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s], [s, c]])
    uv = p_F[:, :2] @ R
    lo = np.concatenate([uv.min(axis=0), [p_F[:, 2].min()]])
    hi = np.concatenate([uv.max(axis=0), [p_F[:, 2].max()]])
    mid = 0.5 * (lo + hi)
    return np.concatenate([R @ mid[:2], [mid[2]]]), yaw, hi - lo


def _yaw_box(p_F: np.ndarray, n_F: np.ndarray | None = None, strong_normals: float = 0.8):
    """Gravity-aligned box around points in the floor frame: (centre (3,), yaw, size (3,)).

    The yaw is that of the minimum-area rectangle, unless the faces' normals give a dominant direction
    that is strong (>= strong_normals) or whose rectangle is nearly as small: a box seen from one
    corner is an L, and the L's minimum-area rectangle is as likely to lie along its diagonal,
    sweeping the free space in front of it (a few stray points beside a face tip the balance too).
    """
    best = _rect(p_F, _min_area_yaw(p_F[:, :2]))
    ny = _normal_yaw(n_F)
    if ny is not None:
        cand = _rect(p_F, ny[0])
        if ny[1] >= strong_normals or np.prod(cand[2][:2]) <= 1.15 * np.prod(best[2][:2]):
            best = cand
    return best


def _label_cells(ijk: np.ndarray):
    """26-connected components of occupied grid cells. ijk (n, 3) int -> labels (n,) int, count."""
    from scipy import ndimage

    lo = ijk.min(axis=0)
    idx = ijk - lo
    dims = idx.max(axis=0) + 1
    check_alloc(tuple(dims), 5, "obstacle clustering grid (bool cells + int32 labels; raise [obstacles] grid)")
    grid = np.zeros(dims, dtype=bool)
    grid[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    lab, n = ndimage.label(grid, structure=np.ones((3, 3, 3), bool))
    return lab[idx[:, 0], idx[:, 1], idx[:, 2]] - 1, n


def _z_runs(p_F: np.ndarray, g: float) -> list[tuple[np.ndarray, float, float]]:
    """Cut a cluster where its horizontal footprint changes (a table top from its legs).

    Footprint per height slice = summed min-area-rectangle areas of the slice's 2D components.
    Returns index arrays into p_F, one per run of similar footprint.
    """
    import cv2
    from scipy import ndimage

    k0 = np.floor(p_F[:, 2] / g).astype(int)
    kmin = int(k0.min())
    k = k0 - kmin
    nz = k.max() + 1
    if nz < 4:
        return [(np.arange(len(p_F)), -np.inf, np.inf)]
    ij = np.floor(p_F[:, :2] / g).astype(int)
    ij -= ij.min(axis=0)
    dims = ij.max(axis=0) + 1
    area = np.zeros(nz)
    for z in range(nz):  # one pass per height slice (tens), not per point
        sel = k == z
        if not sel.any():
            continue
        grid = np.zeros(dims, bool)
        grid[ij[sel, 0], ij[sel, 1]] = True
        lab, n = ndimage.label(grid, structure=np.ones((3, 3), bool))
        cl = lab[ij[sel, 0], ij[sel, 1]]
        pts = p_F[sel, :2]
        for c in range(1, n + 1):
            q = pts[cl == c]
            if len(q) >= 3:
                (_, _), (w, h), _ = cv2.minAreaRect(q.astype(np.float32))
                area[z] += (w + g) * (h + g)
            else:
                area[z] += g * g
    # runs of slices whose footprint stays within a factor of 2.5 of the run's running median
    cuts = [0]
    run_vals: list[float] = []
    for z in range(nz):
        a = area[z]
        if a <= 0:
            continue
        if run_vals:
            m = float(np.median(run_vals))
            if (a > 2.5 * m or a < m / 2.5) and z - cuts[-1] >= 2:
                cuts.append(z)
                run_vals = []
        run_vals.append(a)
    cuts.append(nz)
    # each run with the heights of its cuts (-inf/inf at the ends): pieces are extended to the cut
    # planes so no sliver between two runs is left uncovered
    out = []
    for ci, (a, b) in enumerate(zip(cuts[:-1], cuts[1:])):
        sel = np.flatnonzero((k >= a) & (k < b))
        if len(sel):
            lo = -np.inf if ci == 0 else (a + kmin) * g
            hi = np.inf if ci == len(cuts) - 2 else (b + kmin) * g
            out.append((sel, lo, hi))
    return out


def _bbox_cells(grid: np.ndarray) -> int:
    """Summed bounding-box volumes (in cells) of the 26-connected components of a 3D bool grid."""
    from scipy import ndimage

    lab, _ = ndimage.label(grid, structure=np.ones((3, 3, 3), bool))
    return sum(int(np.prod([s.stop - s.start for s in o])) for o in ndimage.find_objects(lab) if o is not None)


def _split_heights(p_F: np.ndarray, g: float, gain: float, min_points: int, depth: int = 3,
                   lo: float = -np.inf, hi: float = np.inf, max_candidates: int = 24
                   ) -> list[tuple[np.ndarray, float, float]]:
    """Recursively cut a piece at the height that most shrinks the boxes of what falls apart, while
    the cut saves enough: the bounding boxes of the connected parts on both sides together below
    `gain` times the piece's own.

    _z_runs cuts where the summed footprint changes between height slices; a table top's sparse
    underside edge (a strip of points along one side, centimetres below the top's slab) hardly
    changes it, joins the legs under it, and turns two 5 cm legs into one box spanning both. Only
    horizontal cuts: a box seen from two sides is an L in plan view, and cutting that would leave its
    unseen inside free. p_F (n, 3) in the floor frame -> (indices into p_F, height of the cut below,
    of the cut above) per connected part (lo/hi where there is none), covering every point.
    """
    n = len(p_F)
    whole = [(np.arange(n), lo, hi)]
    if depth <= 0 or n < 2 * min_points:
        return whole
    ijk = np.floor(p_F / g).astype(np.int64)
    k0 = ijk.min(axis=0)
    ijk -= k0
    dims = ijk.max(axis=0) + 1
    if dims[2] < 2:
        return whole
    occ = np.zeros(dims, bool)
    occ[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = True
    below_n = np.cumsum(np.bincount(ijk[:, 2], minlength=dims[2]))
    cand = [c for c in range(1, dims[2]) if min_points <= below_n[c - 1] <= n - min_points]
    if not cand:
        return whole
    cost = lambda c: _bbox_cells(occ[:, :, :c]) + _bbox_cells(occ[:, :, c:])
    step = max(1, len(cand) // max_candidates)
    tried = {c: cost(c) for c in cand[::step]}
    c_best = min(tried, key=tried.get)
    for c in cand:  # refine around the coarse optimum
        if abs(c - c_best) < step and c not in tried:
            tried[c] = cost(c)
    c_best = min(tried, key=tried.get)
    if tried[c_best] >= gain * _bbox_cells(occ):
        return whole
    z_cut = float((c_best + k0[2]) * g)
    out = []
    for side, a, b in ((ijk[:, 2] < c_best, lo, z_cut), (ijk[:, 2] >= c_best, z_cut, hi)):
        idx = np.flatnonzero(side)
        lab, nlab = _label_cells(ijk[idx])
        sizes = np.bincount(lab, minlength=nlab)
        big = sizes >= min_points
        if big.any() and not big.all():
            # crumbs the cut severed (they hung on through the other side) join the nearest part
            from scipy.spatial import cKDTree

            in_big = big[lab]
            _, j = cKDTree(p_F[idx[in_big]]).query(p_F[idx[~in_big]])
            lab[~in_big] = lab[in_big][j]
        for comp in np.flatnonzero(np.bincount(lab, minlength=nlab)):
            part = idx[lab == comp]
            out += [(part[sub], a2, b2) for sub, a2, b2 in
                    _split_heights(p_F[part], g, gain, min_points, depth - 1, a, b, max_candidates)]
    return out


def _walls(p_F: np.ndarray, cfg: ObstaclesConfig, seed: int = 0):
    """Large vertical planes -> list of (indices into p_F, wall frame R (3,3) columns u, normal, z)."""
    import open3d as o3d

    o3d.utility.random.seed(seed)
    remaining = np.arange(len(p_F))
    walls = []
    skipped = np.zeros(0, int)   # inliers of planes that are not walls: back in the pool afterwards
    for _ in range(3 * cfg.max_walls):
        if len(walls) >= cfg.max_walls or len(remaining) < cfg.wall_min_points:
            break
        n, d, inl = _ransac_plane(p_F[remaining], cfg.wall_distance, seed)
        if len(inl) < cfg.wall_min_points:
            break
        if abs(n[2]) > np.sin(np.radians(10.0)):
            skipped = np.concatenate([skipped, remaining[inl]])  # a table top, a box face
            remaining = np.delete(remaining, inl)
            continue
        n_h = n[:2] / np.linalg.norm(n[:2])
        u = np.array([-n_h[1], n_h[0]])
        q = p_F[remaining[inl]]
        s = q[:, :2] @ u
        # the wall is the longest 1D-connected stretch along u (a plane fit also catches faces in line)
        order = np.sort(s)
        gaps = np.flatnonzero(np.diff(order) > 3 * cfg.grid)
        bounds = np.concatenate([[order[0]], order[gaps + 1]]), np.concatenate([order[gaps], [order[-1]]])
        lengths = bounds[1] - bounds[0]
        j = int(np.argmax(lengths))
        if lengths[j] < cfg.wall_min_length:
            skipped = np.concatenate([skipped, remaining[inl]])
            remaining = np.delete(remaining, inl)
            continue
        sel = (s >= bounds[0][j]) & (s <= bounds[1][j])
        q = q[sel]
        # the far face of a thick panel and points just off the plane belong to the same wall
        r = p_F[remaining]
        dist = r @ n + d
        along = r[:, :2] @ u
        grab = (np.abs(dist) <= cfg.wall_thickness) & (along >= bounds[0][j]) & (along <= bounds[1][j]) & \
               (r[:, 2] >= q[:, 2].min() - cfg.grid) & (r[:, 2] <= q[:, 2].max() + cfg.grid)
        walls.append(remaining[grab])
        remaining = remaining[~grab]
    return walls


def _wall_box(q: np.ndarray, cfg: ObstaclesConfig):
    """Thin gravity-aligned box of a wall's points (floor frame): full extent along the wall and in
    height, but the thickness from the 2nd-98th percentile across it: a far wall's depth noise (cm)
    is symmetric about the surface, and min/max would push the box several cm into free space."""
    c = q[:, :2] - q[:, :2].mean(axis=0)
    _, _, vt = np.linalg.svd(c, full_matrices=False)
    u = vt[0]
    yaw = float(np.arctan2(u[1], u[0]))
    R2 = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    uv = q[:, :2] @ R2
    lo = np.array([uv[:, 0].min(), np.percentile(uv[:, 1], 2), q[:, 2].min()])
    hi = np.array([uv[:, 0].max(), np.percentile(uv[:, 1], 98), q[:, 2].max()])
    mid = 0.5 * (lo + hi)
    centre = np.concatenate([R2 @ mid[:2], [mid[2]]])
    T = make_T(np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]]), centre)
    return T, hi - lo


def _fringe(p_F: np.ndarray, centre: np.ndarray, yaw: float, g: float, density: float, tol: float) -> np.ndarray:
    """(n,) bool: the points inside the dense core of a piece along both horizontal box axes.

    Along each axis the points are binned (g); the core runs from the first to the last bin holding
    at least `density` times the median non-empty bin, and points more than tol beyond it are a
    fringe: mixed pixels that veil a box's vertical edges from one viewpoint after another lie a few
    centimetres outside its faces, a few per bin, while a face holds its points densely up to its edge.
    """
    c, s = np.cos(yaw), np.sin(yaw)
    uv = (p_F[:, :2] - centre[:2]) @ np.array([[c, -s], [s, c]])
    keep = np.ones(len(p_F), bool)
    for ax in range(2):
        x = uv[:, ax]
        lo = x.min()
        b = np.floor((x - lo) / g).astype(np.int64)
        h = np.bincount(b)
        dense = np.flatnonzero(h >= density * np.median(h[h > 0]))
        keep &= (x >= lo + dense[0] * g - tol) & (x <= lo + (dense[-1] + 1) * g + tol)
    return keep


def _box_from(p_F: np.ndarray, cfg: ObstaclesConfig, n_F: np.ndarray | None = None):
    """Best box around points in the floor frame: (T_floor_box (4,4), size (3,), kind)."""
    centre, yaw, size = _yaw_box(p_F, n_F)
    # a top face keeps its rim: a disc's outermost chords are short, so a pedestal's top looks like a
    # sparse fringe to the trims below (veils hang along the rays, not facing up). Its top only:
    # floor points beside a box's base face up too.
    top_face = np.zeros(len(p_F), bool) if n_F is None else \
        (np.abs(n_F[:, 2]) > 0.9) & (p_F[:, 2] >= p_F[:, 2].max() - cfg.grid)
    if cfg.fringe_density > 0 and len(p_F) >= cfg.fringe_min_points:
        inl = _fringe(p_F, centre, yaw, cfg.grid, cfg.fringe_density, cfg.fringe_tolerance) | top_face
        if 0 < (~inl).sum() <= cfg.fringe_max_share * len(p_F):
            p_F, top_face = p_F[inl], top_face[inl]
            n_F = None if n_F is None else n_F[inl]
            centre, yaw, size = _yaw_box(p_F, n_F)
    if cfg.trim_share > 0 and len(p_F) >= cfg.trim_min_points:
        # stray points (mixed-pixel veils at a vertical edge, a fringe) stretch a large box by many
        # centimetres: drop the few points beyond the trim_share quantiles (+ trim_tolerance) across
        # the box's horizontal axes and fit again
        c, s_ = np.cos(yaw), np.sin(yaw)
        uv = (p_F[:, :2] - centre[:2]) @ np.array([[c, -s_], [s_, c]])
        lo = np.quantile(uv, cfg.trim_share, axis=0) - cfg.trim_tolerance
        hi = np.quantile(uv, 1 - cfg.trim_share, axis=0) + cfg.trim_tolerance
        inl = np.all((uv >= lo) & (uv <= hi), axis=1) | top_face
        if 0 < (~inl).sum() < len(p_F) and inl.sum() >= 3:
            p_F = p_F[inl]
            n_F = None if n_F is None else n_F[inl]
            centre, yaw, size = _yaw_box(p_F, n_F)
    T = make_T(np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]]), centre)
    kind = "yaw"
    if len(p_F) >= 10 and cfg.allow_oriented:
        import open3d as o3d

        try:
            obb = o3d.geometry.OrientedBoundingBox.create_from_points(
                o3d.utility.Vector3dVector(p_F), robust=True)
            ext = np.asarray(obb.extent)
            if np.prod(ext + cfg.grid) < cfg.oriented_gain * np.prod(size + cfg.grid):
                R = np.asarray(obb.R).copy()
                if np.linalg.det(R) < 0:
                    R[:, 2] *= -1
                c = np.asarray(obb.center)
                # re-fit the extent exactly in that orientation (the robust OBB may be loose or tight)
                q = (p_F - c) @ R
                lo, hi = q.min(axis=0), q.max(axis=0)
                T = make_T(R, c + R @ (0.5 * (lo + hi)))
                size = hi - lo
                kind = "oriented"
        except RuntimeError:
            pass
    return T, size, kind


def _in_footprint(T: np.ndarray, size: np.ndarray, xy: np.ndarray, tol: float) -> bool:
    q = T[:2, :2].T @ (xy - T[:2, 3])
    return bool(np.all(np.abs(q) <= 0.5 * size[:2] + tol))


def _bridge_gaps(boxes: list, cfg: ObstaclesConfig) -> None:
    """Close vertical gaps above thin pieces (in place, floor frame, before the margin).

    A thin table leg is nearly all depth edge: the map holds it in pieces, and the stretches between
    them (and up to the table top) belong to the leg too. A thin piece (both horizontal sides <=
    bridge_max_width) is extended up to the bottom of the nearest box above it, at most bridge_max_gap
    away, that stands over it (either box's centre inside the other's footprint)."""
    for i, (T, size, kind, _) in enumerate(boxes):
        if kind not in ("yaw", "small") or max(size[0], size[1]) > cfg.bridge_max_width:
            continue
        top = T[2, 3] + 0.5 * size[2]
        best = None
        for j, (T2, size2, kind2, _) in enumerate(boxes):
            if j == i or kind2 in ("oriented", "wall"):
                continue
            bottom2 = T2[2, 3] - 0.5 * size2[2]
            gap = bottom2 - top
            if not (0 < gap <= cfg.bridge_max_gap) or (best is not None and gap >= best):
                continue
            if _in_footprint(T2, size2, T[:2, 3], cfg.grid) or _in_footprint(T, size, T2[:2, 3], cfg.grid):
                best = gap
        if best is not None:
            lo = T[2, 3] - 0.5 * size[2]
            size[2] = top + best - lo
            T[2, 3] = lo + 0.5 * size[2]


def _corners_xy(T: np.ndarray, size: np.ndarray) -> np.ndarray:
    """(4, 2) footprint corners of a gravity-aligned box (floor frame)."""
    h = 0.5 * size[:2]
    local = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * h
    return local @ T[:2, :2].T + T[:2, 3]


def _merge_stacked(boxes: list, cfg: ObstaclesConfig) -> list:
    """Merge gravity-aligned boxes stacked on one another into one where the box around both is hardly
    larger than the two (<= 1 + merge_gain times their volumes).

    A face's base seen through multipath recedes a few centimetres, and a cut there leaves the lower
    box narrower than the object; a leg held in pieces by the map is one leg. A table top over its legs
    is not merged: the box around both is many times their volume. Greedy, best pair first.
    """
    boxes = list(boxes)

    def z_range(b):
        return b[0][2, 3] - 0.5 * b[1][2], b[0][2, 3] + 0.5 * b[1][2]

    def merged(a, b):
        big = a if np.prod(a[1]) >= np.prod(b[1]) else b
        yaw = float(np.arctan2(big[0][1, 0], big[0][0, 0]))
        xy = np.vstack([_corners_xy(a[0], a[1]), _corners_xy(b[0], b[1])])
        lo_z, hi_z = min(z_range(a)[0], z_range(b)[0]), max(z_range(a)[1], z_range(b)[1])
        pts = np.c_[xy, np.r_[np.full(4, lo_z), np.full(4, hi_z)]]
        centre, yaw, size = _rect(pts, yaw)
        T = make_T(np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]]), centre)
        return (T, size, "yaw", np.concatenate([a[3], b[3]]))

    def yaw_of(b):
        return np.degrees(np.arctan2(b[0][1, 0], b[0][0, 0])) % 90

    while True:
        best = None
        for i in range(len(boxes)):
            a = boxes[i]
            if a[2] not in ("yaw", "small"):
                continue
            for j in range(i + 1, len(boxes)):
                b = boxes[j]
                if b[2] not in ("yaw", "small"):
                    continue
                (a0, a1), (b0, b1) = z_range(a), z_range(b)
                if a0 > b1 + cfg.grid or b0 > a1 + cfg.grid:
                    continue
                if not (_in_footprint(a[0], a[1], b[0][:2, 3], 0.0) or _in_footprint(b[0], b[1], a[0][:2, 3], 0.0)):
                    continue
                dy = abs(yaw_of(a) - yaw_of(b))
                if min(dy, 90 - dy) > cfg.merge_max_yaw_deg:
                    continue
                m = merged(a, b)
                ratio = np.prod(m[1] + cfg.grid) / (np.prod(a[1] + cfg.grid) + np.prod(b[1] + cfg.grid))
                if ratio <= 1 + cfg.merge_gain and (best is None or ratio < best[0]):
                    best = (ratio, i, j, m)
        if best is None:
            return boxes
        _, i, j, m = best
        boxes = [b for k, b in enumerate(boxes) if k not in (i, j)] + [m]


def find_obstacles(points: np.ndarray, frames: np.ndarray | None, cfg: ObstaclesConfig, voxel: float,
                   registration_error: float = 0.0, up_hint: np.ndarray | None = None,
                   normals: np.ndarray | None = None, camera_positions: np.ndarray | None = None,
                   pixel_angle: float = 0.0) -> ObstacleResult:
    """Floor plane and conservative boxes from fused map points (n, 3) (frames (n,) = frames that saw
    each, normals (n, 3) optional: they give boxes their yaw).

    camera_positions (k, 3) and pixel_angle (rad, scanmap.camera.pixel_pitch) widen each box's margin
    by cfg.edge_pixels pixel footprints at the range its points were seen from: the flying-pixel
    filter takes the outermost pixel of every silhouette, so the surface reaches that far beyond
    the map's last points (8 mm at 4 m)."""
    points = np.asarray(points, dtype=float)
    if len(points) < 100:
        raise ScanmapError(f"map has only {len(points)} points: too few to find a floor and obstacles")
    if up_hint is None:
        up_hint = np.array([0.0, 0.0, 1.0])
    n, d, floor_in = find_floor(points, up_hint, cfg)
    R_wf = _basis_from_up(n)
    o = -d * n
    T_world_floor = make_T(R_wf, o)
    p_F = (points - o) @ R_wf
    n_F = None if normals is None else np.asarray(normals, dtype=float) @ R_wf
    margin = 0.5 * voxel + registration_error + cfg.margin_extra
    labels = np.full(len(points), -1, int)
    labels[floor_in] = -2
    above = (p_F[:, 2] > cfg.floor_clearance) & (p_F[:, 2] < cfg.max_height)
    if frames is not None:
        above &= np.asarray(frames) >= cfg.min_cluster_frames
    idx_above = np.flatnonzero(above)
    boxes: list[tuple[np.ndarray, np.ndarray, str, np.ndarray]] = []  # T_floor_box, size, kind, point indices

    # walls and fences
    wall_sets = _walls(p_F[idx_above], cfg) if cfg.walls and len(idx_above) else []
    taken = np.zeros(len(idx_above), bool)
    for w in wall_sets:
        q = p_F[idx_above[w]]
        T, size = _wall_box(q, cfg)
        boxes.append((T, size, "wall", idx_above[w]))
        taken[w] = True
    rest = idx_above[~taken]

    # clusters of the rest
    n_noise = 0
    if len(rest):
        ijk = np.floor(p_F[rest] / cfg.grid).astype(np.int64)
        lab, nlab = _label_cells(ijk)
        for c in range(nlab):
            members = rest[lab == c]
            if len(members) < cfg.min_cluster_points:
                n_noise += len(members)
                continue
            for run, cut_lo, cut_hi in _z_runs(p_F[members], cfg.grid):
                part = members[run]
                ijk2 = np.floor(p_F[part] / cfg.grid).astype(np.int64)
                lab2, n2 = _label_cells(ijk2)
                pieces = []
                for c2 in range(n2):
                    piece = part[lab2 == c2]
                    if cfg.height_split_gain > 0:
                        pieces += [(piece[s], lo, hi) for s, lo, hi in _split_heights(
                            p_F[piece], cfg.grid, cfg.height_split_gain, cfg.min_piece_points, lo=cut_lo, hi=cut_hi)]
                    else:
                        pieces.append((piece, cut_lo, cut_hi))
                for piece, piece_lo, piece_hi in pieces:
                    if len(piece) < cfg.min_piece_points:
                        # too small to stand alone (a leg's end, a fringe): still an observed surface
                        piece_kind = "small"
                    else:
                        piece_kind = None
                    T, size, kind = _box_from(p_F[piece], cfg, None if n_F is None else n_F[piece])
                    if kind != "oriented":
                        lo_z, hi_z = T[2, 3] - 0.5 * size[2], T[2, 3] + 0.5 * size[2]
                        if np.isfinite(piece_lo) and lo_z - piece_lo < 2 * cfg.grid:
                            lo_z = piece_lo
                        if np.isfinite(piece_hi) and piece_hi - hi_z < 2 * cfg.grid:
                            hi_z = piece_hi
                        T[2, 3], size[2] = 0.5 * (lo_z + hi_z), hi_z - lo_z
                    boxes.append((T, size, piece_kind or kind, piece))

    if cfg.bridge_max_gap > 0:
        _bridge_gaps(boxes, cfg)
    if cfg.merge_gain >= 0:
        boxes = _merge_stacked(boxes, cfg)

    margin_max = margin
    # per box and box axis: margin + the footprint of the silhouette pixel the flying-pixel filter took
    foot = None
    if camera_positions is not None and len(camera_positions) and pixel_angle > 0 and cfg.edge_pixels > 0 and boxes:
        from scipy.spatial import cKDTree

        cams_F = (np.asarray(camera_positions, float) - o) @ R_wf
        rng, j = cKDTree(cams_F).query(p_F)
        ray = (p_F - cams_F[j]) / np.maximum(rng, 1e-9)[:, None]
        foot = (rng * cfg.edge_pixels * pixel_angle, ray)
    scene_boxes = []
    for bi, (T, size, kind, members) in enumerate(boxes):
        margin_v = np.full(3, margin)
        if foot is not None and len(members):
            base, ray = foot[0][members], foot[1][members]
            along = np.ones((len(members), 3))
            if n_F is not None:
                # on a surface seen obliquely (a table top from 3 m) a pixel is stretched by 1 / cos
                # along the ray's direction in the surface: the rim is lost farther out that way
                nn = n_F[members]
                cos = np.abs(np.einsum("ij,ij->i", ray, nn))
                t = ray - np.einsum("ij,ij->i", ray, nn)[:, None] * nn
                t /= np.maximum(np.linalg.norm(t, axis=1), 1e-9)[:, None]
                along = np.maximum(1.0, np.abs(t @ T[:3, :3]) / np.maximum(cos, cfg.edge_min_cos)[:, None])
            margin_v += np.percentile(base[:, None] * along, cfg.edge_percentile, axis=0)
        size = np.maximum(size, cfg.min_box_size) + 2 * margin_v
        T = T.copy()
        bottom = T[2, 3] - 0.5 * abs(T[2, :3]) @ size if kind != "oriented" else None
        if kind != "oriented" and bottom is not None and bottom < cfg.floor_clearance + margin_v[2] + cfg.grid:
            # stands on the floor: extend it down to the floor surface
            top = T[2, 3] + 0.5 * size[2]
            new_bottom = 0.0
            size[2] = top - new_bottom
            T[2, 3] = 0.5 * (top + new_bottom)
        T_world_box = T_world_floor @ T
        scene_boxes.append(Box(f"{kind}_{bi}", T_world_box, size))
        labels[members] = bi
        margin_max = max(margin_max, float(margin_v.max()))
    floor = Plane("floor", n, d)
    scene = ObstacleScene(boxes=scene_boxes, planes=[floor], cylinders=[], spheres=[], frame="map")
    stats = {"boxes": len(scene_boxes), "walls": len(wall_sets), "noise_points": int(n_noise),
             "floor_points": int(floor_in.sum()), "margin_m": margin,
             "margin_max_m": margin_max,
             "box_volume_m3": float(sum(b.volume for b in scene_boxes))}
    return ObstacleResult(scene, T_world_floor, margin, labels, stats)
