"""Clusters of occupied cells cut into pieces (a table top from its legs, the legs from each other),
each with its tightest box: gravity-aligned with a yaw from its faces' normals or its minimum-area
rectangle (after a sparse fringe of stray points is trimmed), or oriented where that is much smaller."""
from __future__ import annotations

import numpy as np

from scanmap.config import ObstaclesConfig
from scanmap.safeio import check_alloc

from .boxes import Box, rect, yaw_pose


def label_cells(ijk: np.ndarray) -> tuple[np.ndarray, int]:
    """26-connected components of occupied grid cells. ijk (n, 3) int -> labels (n,) int, count.

    Sparse: cells are keyed and joined with their 13 forward neighbours found by key, so memory and
    time grow with the occupied cells, not with their bounding box."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    if len(ijk) == 0:
        return np.zeros(0, int), 0
    keys, inv = np.unique(cell_keys(ijk), return_inverse=True)
    inv = inv.reshape(-1)
    rows, cols = [], []
    for delta in cell_keys(_FORWARD) - cell_keys(np.zeros((1, 3), np.int64)):
        k = keys + delta
        pos = np.minimum(np.searchsorted(keys, k), len(keys) - 1)
        hit = keys[pos] == k
        rows.append(np.flatnonzero(hit))
        cols.append(pos[hit])
    r, c = np.concatenate(rows), np.concatenate(cols)
    g = coo_matrix((np.ones(len(r), np.int8), (r, c)), shape=(len(keys), len(keys)))
    n, lab = connected_components(g, directed=False)
    return lab[inv], int(n)


_FORWARD = np.array([(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)
                     if (i, j, k) > (0, 0, 0)], np.int64)


def cell_keys(ijk: np.ndarray) -> np.ndarray:
    """(n,) int64 key per cell (n, 3) int (21 bits per axis, offset so negatives fit; a key plus the
    key difference of an offset is the key of the offset cell)."""
    o = ijk.astype(np.int64) + (1 << 20)
    return (o[:, 0] << 42) | (o[:, 1] << 21) | o[:, 2]


def min_area_yaw(xy: np.ndarray) -> float:
    import cv2

    if len(xy) < 3:
        return 0.0
    (_, _), (_, _), ang = cv2.minAreaRect(xy.astype(np.float32))
    return float(np.radians(ang))


def normal_yaw(n_F: np.ndarray | None) -> tuple[float, float] | None:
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


_FACING_NEAR = 1.25      # facing_yaw's rectangle may be this much larger than the minimum-area one


def facing_yaw(n_F: np.ndarray | None, min_strength: float = 0.5) -> tuple[float, float] | None:
    """The mean direction of horizontal-facing normals (n, 3) and its strength (0..1: the length of
    the mean of exp(i yaw)), or None where they do not share one (a round piece seen all round)."""
    if n_F is None or len(n_F) < 10:
        return None
    side = np.abs(n_F[:, 2]) < 0.5
    if side.sum() < 10:
        return None
    z = np.exp(1j * np.arctan2(n_F[side, 1], n_F[side, 0])).mean()
    return (float(np.angle(z)), float(abs(z))) if abs(z) >= min_strength else None


def yaw_box(p_F: np.ndarray, n_F: np.ndarray | None = None, strong_normals: float = 0.8, facing: bool = False):
    """Gravity-aligned box around points in the floor frame: (centre (3,), yaw, size (3,)).

    The yaw is that of the minimum-area rectangle, unless the faces' normals give a dominant direction
    that is strong (>= strong_normals) or whose rectangle is nearly as small: a box seen from one
    corner is an L, and the L's minimum-area rectangle is as likely to lie along its diagonal,
    sweeping the free space in front of it (a few stray points beside a face tip the balance too).
    facing: without such a direction, the normals' mean direction may serve the same way (facing_yaw).
    """
    best = rect(p_F, min_area_yaw(p_F[:, :2]))
    # a round piece seen from one side (a pedestal's near half) has no face direction, and its
    # minimum-area yaw follows the ends of the seen arc, a few points that differ by degrees between
    # two sessions of the cell (#20); the mean of its normals is an average over all of them
    ny, near = normal_yaw(n_F), 1.15
    if ny is None and facing and (fy := facing_yaw(n_F)) is not None:
        # taken only where its rectangle is nearly as small; a half disc's minimum-area yaw has two
        # near minima, the chord's and one about 40 deg off it, 15-20 % apart
        ny, near = (fy[0], 0.0), _FACING_NEAR
    if ny is not None:
        cand = rect(p_F, ny[0])
        if ny[1] >= strong_normals or np.prod(cand[2][:2]) <= near * np.prod(best[2][:2]):
            best = cand
    return best


def snap_yaw(p_F: np.ndarray, fit: tuple, gain: float) -> tuple:
    """The box fit (centre, yaw, size) of points p_F (n, 3) turned onto the grid's axes where that
    makes its footprint at most `gain` larger: a round or ragged piece has no yaw of its own, and
    one drawn from its noise differs from one session of the cell to the next (0 = off)."""
    if gain <= 0:
        return fit
    d = abs((fit[1] + np.pi / 4) % (np.pi / 2) - np.pi / 4)
    if d < 1e-12:
        return fit
    cand = rect(p_F, 0.0)
    return cand if np.prod(cand[2][:2]) <= (1 + gain) * np.prod(fit[2][:2]) else fit


def _slice_footprints(p_F: np.ndarray, k: np.ndarray, nz: int, g: float) -> np.ndarray:
    """(nz,) summed min-area-rectangle areas of the 2D components of each height slice k."""
    import cv2
    from scipy import ndimage

    ij = np.floor(p_F[:, :2] / g).astype(int)
    ij -= ij.min(axis=0)
    dims = ij.max(axis=0) + 1
    check_alloc(tuple(dims), 5, "obstacle footprint grid (bool cells + int32 labels; raise [obstacles] grid)")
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
    return area


def z_runs(p_F: np.ndarray, g: float) -> list[tuple[np.ndarray, float, float]]:
    """Cut a cluster where its horizontal footprint changes (a table top from its legs).

    Returns (index array into p_F, height of the cut below, of the cut above; -inf/inf at the ends)
    per run of slices whose footprint stays within a factor of 2.5 of the run's running median.
    """
    k0 = np.floor(p_F[:, 2] / g).astype(int)
    kmin = int(k0.min())
    k = k0 - kmin
    nz = k.max() + 1
    if nz < 4:
        return [(np.arange(len(p_F)), -np.inf, np.inf)]
    area = _slice_footprints(p_F, k, nz, g)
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
    # pieces are extended to the cut planes so no sliver between two runs is left uncovered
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


def _best_height_cut(p_F: np.ndarray, g: float, min_points: int, max_candidates: int):
    """(cell index array (n, 3), occupancy grid, best cut level, its cost, the uncut cost) or None."""
    n = len(p_F)
    ijk = np.floor(p_F / g).astype(np.int64)
    ijk -= ijk.min(axis=0)
    dims = ijk.max(axis=0) + 1
    if dims[2] < 2:
        return None
    check_alloc(tuple(dims), 5, "obstacle height-cut grid (bool cells + int32 labels; raise [obstacles] grid)")
    occ = np.zeros(dims, bool)
    occ[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = True
    below_n = np.cumsum(np.bincount(ijk[:, 2], minlength=dims[2]))
    cand = [c for c in range(1, dims[2]) if min_points <= below_n[c - 1] <= n - min_points]
    if not cand:
        return None
    cost = lambda c: _bbox_cells(occ[:, :, :c]) + _bbox_cells(occ[:, :, c:])
    step = max(1, len(cand) // max_candidates)
    tried = {c: cost(c) for c in cand[::step]}
    c_best = min(tried, key=tried.get)
    for c in cand:  # refine around the coarse optimum
        if abs(c - c_best) < step and c not in tried:
            tried[c] = cost(c)
    c_best = min(tried, key=tried.get)
    return ijk, c_best, tried[c_best], _bbox_cells(occ)


def _parts(p_F: np.ndarray, ijk: np.ndarray, idx: np.ndarray, min_points: int) -> list[np.ndarray]:
    """Connected parts of cells ijk[idx] (indices into p_F); crumbs under min_points join the nearest part."""
    lab, nlab = label_cells(ijk[idx])
    big = np.bincount(lab, minlength=nlab) >= min_points
    if big.any() and not big.all():
        # crumbs the cut severed (they hung on through the other side) join the nearest part
        from scipy.spatial import cKDTree

        in_big = big[lab]
        _, j = cKDTree(p_F[idx[in_big]]).query(p_F[idx[~in_big]])
        lab[~in_big] = lab[in_big][j]
    return [idx[lab == comp] for comp in np.flatnonzero(np.bincount(lab, minlength=nlab))]


def split_heights(p_F: np.ndarray, g: float, gain: float, min_points: int, depth: int = 3,
                  lo: float = -np.inf, hi: float = np.inf, max_candidates: int = 24
                  ) -> list[tuple[np.ndarray, float, float]]:
    """Recursively cut a piece at the height that most shrinks the boxes of what falls apart, while
    the cut saves enough: the bounding boxes of the connected parts on both sides together below
    `gain` times the piece's own.

    z_runs cuts where the summed footprint changes between height slices; a table top's sparse
    underside edge (a strip of points along one side, centimetres below the top's slab) hardly
    changes it, joins the legs under it, and turns two 5 cm legs into one box spanning both. Only
    horizontal cuts: a box seen from two sides is an L in plan view, and cutting that would leave its
    unseen inside free. p_F (n, 3) in the floor frame -> (indices into p_F, height of the cut below,
    of the cut above) per connected part (lo/hi where there is none), covering every point.
    """
    whole = [(np.arange(len(p_F)), lo, hi)]
    if depth <= 0 or len(p_F) < 2 * min_points:
        return whole
    best = _best_height_cut(p_F, g, min_points, max_candidates)
    if best is None or best[2] >= gain * best[3]:
        return whole
    ijk, c_best = best[0], best[1]
    z_cut = float(np.floor(p_F[:, 2] / g).min() + c_best) * g
    out = []
    for side, a, b in ((ijk[:, 2] < c_best, lo, z_cut), (ijk[:, 2] >= c_best, z_cut, hi)):
        for part in _parts(p_F, ijk, np.flatnonzero(side), min_points):
            out += [(part[sub], a2, b2) for sub, a2, b2 in
                    split_heights(p_F[part], g, gain, min_points, depth - 1, a, b, max_candidates)]
    return out


def fringe(p_F: np.ndarray, centre: np.ndarray, yaw: float, g: float, density: float, tol: float) -> np.ndarray:
    """(n,) bool: the points inside the dense core of a piece along both horizontal box axes.

    Along each axis the points are binned (g); the core runs from the first to the last bin holding
    at least `density` times the median non-empty bin, and points more than tol beyond it are a
    fringe: mixed pixels that veil a box's vertical edges from one viewpoint after another lie a few
    centimetres outside its faces, a few per bin, while a face holds its points densely up to its edge.
    """
    uv = (p_F[:, :2] - centre[:2]) @ yaw_pose(yaw, np.zeros(3))[:2, :2]
    return dense_core(uv, g, density, tol)


def dense_core(q: np.ndarray, g: float, density: float, tol: float) -> np.ndarray:
    """(n,) bool: the points q (n, k) (box-frame coordinates) inside the dense core along each of the
    k axes: binned by g, from the first to the last bin holding at least `density` times the median
    non-empty bin, + tol (fringe's test)."""
    keep = np.ones(len(q), bool)
    for ax in range(q.shape[1]):
        x = q[:, ax]
        lo = x.min()
        b = np.floor((x - lo) / g).astype(np.int64)
        h = np.bincount(b)
        dense = np.flatnonzero(h >= density * np.median(h[h > 0]))
        keep &= (x >= lo + dense[0] * g - tol) & (x <= lo + (dense[-1] + 1) * g + tol)
    return keep


def _trim(p_F: np.ndarray, n_F: np.ndarray | None, cfg: ObstaclesConfig):
    """Points and normals without the sparse fringe and the stray points beyond the trim quantiles;
    returns (p_F, n_F, (centre, yaw, size) of the box around what is left)."""
    fit = yaw_box(p_F, n_F, facing=cfg.yaw_from_facing)
    # a top face keeps its rim: a disc's outermost chords are short, so a pedestal's top looks like a
    # sparse fringe to the trims below (veils hang along the rays, not facing up). Its top only:
    # floor points beside a box's base face up too.
    top_face = np.zeros(len(p_F), bool) if n_F is None else \
        (np.abs(n_F[:, 2]) > 0.9) & (p_F[:, 2] >= p_F[:, 2].max() - cfg.grid)
    if cfg.fringe_density > 0 and len(p_F) >= cfg.fringe_min_points:
        inl = fringe(p_F, fit[0], fit[1], cfg.grid, cfg.fringe_density, cfg.fringe_tolerance) | top_face
        if 0 < (~inl).sum() <= cfg.fringe_max_share * len(p_F):
            p_F, top_face = p_F[inl], top_face[inl]
            n_F = None if n_F is None else n_F[inl]
            fit = yaw_box(p_F, n_F, facing=cfg.yaw_from_facing)
    if cfg.trim_share > 0 and len(p_F) >= cfg.trim_min_points:
        # stray points (mixed-pixel veils at a vertical edge, a fringe) stretch a large box by many
        # centimetres: drop the few points beyond the trim_share quantiles (+ trim_tolerance) across
        # the box's horizontal axes and fit again
        uv = (p_F[:, :2] - fit[0][:2]) @ yaw_pose(fit[1], np.zeros(3))[:2, :2]
        lo = np.quantile(uv, cfg.trim_share, axis=0) - cfg.trim_tolerance
        hi = np.quantile(uv, 1 - cfg.trim_share, axis=0) + cfg.trim_tolerance
        inl = np.all((uv >= lo) & (uv <= hi), axis=1) | top_face
        if 0 < (~inl).sum() < len(p_F) and inl.sum() >= 3:
            p_F = p_F[inl]
            n_F = None if n_F is None else n_F[inl]
            fit = yaw_box(p_F, n_F, facing=cfg.yaw_from_facing)
    return p_F, n_F, fit


_FACES_MIN_M3 = 0.02      # m3: pieces whose gravity-aligned box holds less skip the faces' frame


def _oriented(p_F: np.ndarray, size_yaw: np.ndarray, cfg: ObstaclesConfig, n_F: np.ndarray | None = None):
    """(T (4, 4), size (3,)) of an oriented box around p_F where it is much smaller than size_yaw, or
    None: the smaller of the box on the points' principal axes (Open3D's robust OBB; it must save
    1 - oriented_gain) and the box on the frame of its faces' normals n_F (orient.py: a tipped
    crate; 1 - oriented_faces_gain: most normals lie on its axes, it is no guess)."""
    import open3d as o3d

    from .orient import box_in_frame, face_frame

    fits = []
    try:
        obb = o3d.geometry.OrientedBoundingBox.create_from_points(o3d.utility.Vector3dVector(p_F), robust=True)
        R = np.asarray(obb.R).copy()
        if np.linalg.det(R) < 0:
            R[:, 2] *= -1
        # the extent fitted exactly in that orientation (the robust OBB may be loose or tight)
        fits.append((box_in_frame(p_F, R), cfg.oriented_gain))
    except RuntimeError:
        pass
    # the faces' frame is voted (a few ms a piece, over a thousand pieces on a real map): only where
    # what it can save counts (a tipped crate of 30 cm a side holds 0.027 m3)
    faces_on = n_F is not None and cfg.oriented_faces and np.prod(size_yaw + cfg.grid) >= _FACES_MIN_M3
    R = face_frame(n_F) if faces_on else None
    if R is not None:
        fit = box_in_frame(p_F, R)
        if cfg.fringe_density > 0:
            # a sparse wedge of strays beyond a face (mixed pixels where the tipped box nears the
            # floor) is a fringe, as beside a gravity-aligned box's faces; cover_rest boxes it
            core = dense_core(p_F @ R, cfg.grid, cfg.fringe_density, cfg.fringe_tolerance)
            if 0 < (~core).sum() <= cfg.fringe_max_share * len(p_F):
                fit = box_in_frame(p_F[core], R)
        fits.append((fit, cfg.oriented_faces_gain))
    yaw_v = np.prod(size_yaw + cfg.grid)
    ok = [f for f, gain in fits if np.prod(f[1] + cfg.grid) < gain * yaw_v]
    return min(ok, key=lambda f: float(np.prod(f[1] + cfg.grid))) if ok else None


def box_from(p_F: np.ndarray, cfg: ObstaclesConfig, n_F: np.ndarray | None = None,
             members: np.ndarray | None = None) -> Box:
    """Best box around points p_F (n, 3) in the floor frame (normals n_F (n, 3) optional)."""
    members = np.zeros(0, np.int64) if members is None else members
    p_F, n_F, fit = _trim(p_F, n_F, cfg)
    centre, yaw, size = snap_yaw(p_F, fit, cfg.yaw_snap_gain)
    # an oriented box saves less than the (small) volume of a small piece's box: not worth its convex hull
    worth = np.prod(size + cfg.grid) >= cfg.refine_min_m3
    if len(p_F) >= 10 and cfg.allow_oriented and worth:
        ob = _oriented(p_F, size, cfg, n_F)
        if ob is not None:
            return Box(ob[0], ob[1], "oriented", members)
    return Box(yaw_pose(yaw, centre), size, "yaw", members)


def cluster_boxes(p_F: np.ndarray, n_F: np.ndarray | None, rest: np.ndarray, cfg: ObstaclesConfig):
    """Boxes of the clusters of points p_F[rest] (rest (m,) indices into p_F) and the count of
    points in clusters too small to be anything but noise: (list of Box, noise indices)."""
    boxes: list[Box] = []
    noise = []
    if not len(rest):
        return boxes, np.zeros(0, np.int64)
    lab, nlab = label_cells(np.floor(p_F[rest] / cfg.grid).astype(np.int64))
    order = np.argsort(lab, kind="stable")
    bounds = np.searchsorted(lab[order], np.arange(nlab + 1))
    for c in range(nlab):
        members = rest[order[bounds[c]:bounds[c + 1]]]
        if len(members) < cfg.min_cluster_points:
            noise.append(members)
            continue
        for run, cut_lo, cut_hi in z_runs(p_F[members], cfg.grid):
            boxes += _run_boxes(p_F, n_F, members[run], cut_lo, cut_hi, cfg)
    return boxes, np.concatenate(noise) if noise else np.zeros(0, np.int64)


def _split_worth(p_F: np.ndarray, cfg: ObstaclesConfig) -> bool:
    """Whether height cuts could save refine_min_m3: they save less than the piece's axis-aligned box."""
    return float(np.prod(np.ptp(p_F, axis=0) + cfg.grid)) >= cfg.refine_min_m3


def _run_boxes(p_F, n_F, part: np.ndarray, cut_lo: float, cut_hi: float, cfg: ObstaclesConfig) -> list[Box]:
    """Boxes of the connected pieces of one height run (part: indices into p_F)."""
    lab2, n2 = label_cells(np.floor(p_F[part] / cfg.grid).astype(np.int64))
    pieces = []
    for c2 in range(n2):
        piece = part[lab2 == c2]
        if cfg.height_split_gain > 0 and _split_worth(p_F[piece], cfg):
            pieces += [(piece[s], lo, hi) for s, lo, hi in split_heights(
                p_F[piece], cfg.grid, cfg.height_split_gain, cfg.min_piece_points, lo=cut_lo, hi=cut_hi)]
        else:
            pieces.append((piece, cut_lo, cut_hi))
    out = []
    for piece, piece_lo, piece_hi in pieces:
        b = box_from(p_F[piece], cfg, None if n_F is None else n_F[piece], piece)
        if b.kind != "oriented":
            lo_z, hi_z = b.z_range
            if np.isfinite(piece_lo) and lo_z - piece_lo < 2 * cfg.grid:
                lo_z = piece_lo
            if np.isfinite(piece_hi) and piece_hi - hi_z < 2 * cfg.grid:
                hi_z = piece_hi
            b.set_z_range(lo_z, hi_z)
        if len(piece) < cfg.min_piece_points:
            b.kind = "small"   # too small to stand alone (a leg's end, a fringe): still an observed surface
        out.append(b)
    return out


def refit_oriented(boxes: list[Box], made: list[Box], p_F: np.ndarray, n_F: np.ndarray | None,
                   cfg: ObstaclesConfig) -> list[Box]:
    """The boxes of `boxes` that are not in `made` (merge_stacked's joins of stacked pieces) refitted
    as oriented boxes (box_from) where that is much smaller. z_runs cuts a tipped crate into height
    runs (its footprint changes with the height), each a gravity-aligned slice, and the stack merge
    joins them again into the gravity-aligned box round the whole crate: its oriented box is seen
    only here, on all its points."""
    from .orient import face_frame

    if not (cfg.allow_oriented and cfg.oriented_faces) or n_F is None:
        return boxes
    old = {id(b) for b in made}
    out = []
    for b in boxes:
        # a merged box whose normals are no box's faces keeps its gravity-aligned box: the faces'
        # frame is voted first (box_from's trims and Open3D's box are dearer)
        if id(b) not in old and b.kind == "yaw" and len(b.members) >= 10 and \
                np.prod(b.size + cfg.grid) >= _FACES_MIN_M3 and face_frame(n_F[b.members]) is not None:
            new = box_from(p_F[b.members], cfg, n_F[b.members], b.members)
            if new.kind == "oriented" and np.prod(new.size + cfg.grid) < cfg.oriented_faces_gain * np.prod(b.size + cfg.grid):
                b = new
        out.append(b)
    return out
