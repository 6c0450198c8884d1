"""Weighted voxel fusion of registered clouds, streaming with bounded memory, and an optional TSDF mesh.

Each voxel keeps the weighted sums of positions and normals, the total weight, the number of points
and the number of frames that saw it. Frames are reduced per voxel on arrival (one sort + bincount
on int64 voxel keys) and merged into the map in batches, so memory is the map plus one bounded buffer,
never the raw frames.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from scanmap.arrays import isin_ints, unique_inverse
from scanmap.errors import ScanmapError

_BITS = 21
_OFF = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1


def voxel_keys(points: np.ndarray, voxel: float) -> np.ndarray:
    """(n, 3) metres -> (n,) int64 keys of the voxel grid (21 bits per axis: +-1M voxels, each
    index at least 2 from the field's ends)."""
    ijk = np.floor(np.asarray(points, dtype=np.float64) / voxel).astype(np.int64)
    if ijk.size and (np.abs(ijk).max() >= _OFF - 1):    # a cell's neighbours' keys stay in the grid too
        raise ScanmapError(f"point {np.abs(points).max():.1f} m from the origin is outside the voxel grid "
                           f"(voxel {voxel} m)")
    ijk += _OFF
    return (ijk[:, 0] << (2 * _BITS)) | (ijk[:, 1] << _BITS) | ijk[:, 2]


def unique_voxels(keys: np.ndarray):
    """np.unique(keys, return_inverse=True, return_counts=True) of voxel keys (n,) int64: (keys (m,)
    sorted, inverse (n,), counts (m,)), the same arrays. The keys renumbered over their box of voxels
    (the same order: i, then j, then k) leave room for the index bits of unique_inverse's one sort."""
    def renumbered(k: np.ndarray) -> np.ndarray:
        ijk = [(k >> (2 * _BITS)) & _MASK, (k >> _BITS) & _MASK, k & _MASK]
        lo = [int(c.min()) for c in ijk]
        span = [int(c.max()) - l + 1 for c, l in zip(ijk, lo)]
        if span[0] * span[1] * span[2] >= 1 << 62:
            return np.full(len(k), 1 << 62)      # no room: unique_inverse falls back to np.unique
        return ((ijk[0] - lo[0]) * span[1] + (ijk[1] - lo[1])) * span[2] + (ijk[2] - lo[2])

    return unique_inverse(keys, renumbered)


def key_centres(keys: np.ndarray, voxel: float) -> np.ndarray:
    """Inverse of voxel_keys: (n,) int64 -> (n, 3) voxel centres."""
    ijk = np.stack([(keys >> (2 * _BITS)) & _MASK, (keys >> _BITS) & _MASK, keys & _MASK], axis=1) - _OFF
    return (ijk + 0.5) * voxel


@dataclass
class FusedMap:
    """points (n, 3) float64, normals (n, 3) unit, weights (n,), counts (n,) points, frames (n,) frames seen;
    amplitude (n,) float64: the mean ToF amplitude of the voxel's points (NaN where none had one), None
    when no frame had an amplitude image."""

    points: np.ndarray
    normals: np.ndarray
    weights: np.ndarray
    counts: np.ndarray
    frames: np.ndarray
    voxel: float
    tentative: np.ndarray | None = None   # (n,) bool: voxel made only of tentative points (see VoxelFusion)
    amplitude: np.ndarray | None = None

    def subset(self, keep: np.ndarray) -> "FusedMap":
        return FusedMap(self.points[keep], self.normals[keep], self.weights[keep], self.counts[keep],
                        self.frames[keep], self.voxel, None if self.tentative is None else self.tentative[keep],
                        None if self.amplitude is None else self.amplitude[keep])

    def moved(self, points: np.ndarray, normals: np.ndarray) -> "FusedMap":
        """The same voxels (weights, counts, flags, amplitude) at new positions (n, 3) with new normals (n, 3)."""
        return dataclasses.replace(self, points=points, normals=normals)

    def __len__(self) -> int:
        return int(self.points.shape[0])

    def to_open3d(self):
        import open3d as o3d

        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(self.points))
        pc.normals = o3d.utility.Vector3dVector(self.normals)
        return pc


# rows of the fusion's per-voxel sums (one contiguous row per quantity): weight, weighted position (3),
# weighted normal (3), points, frames, amplitude sum, points with an amplitude
_W, _WP, _WN, _NP, _NF, _AS, _AN, _NROW = 0, slice(1, 4), slice(4, 7), 7, 8, 9, 10, 11


def _reduce(keys: np.ndarray, sums: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sum the columns sharing a key: keys (n,) int64, sums (r, n) -> (unique keys (m,) sorted, sums (r, m)).
    One sort (unique_voxels), then one bincount (a scatter-add in input order) per contiguous row."""
    uk, inv, _ = unique_voxels(keys)
    return uk, np.stack([np.bincount(inv, row, uk.shape[0]) for row in sums])


class VoxelFusion:
    """Streaming weighted voxel fusion (a class because it holds the growing map between frames)."""

    def __init__(self, voxel: float, buffer_points: int = 1_000_000):
        if not (voxel > 0 and np.isfinite(voxel)):
            raise ScanmapError(f"voxel size must be positive, got {voxel}")
        self.voxel = float(voxel)
        self.buffer_points = int(buffer_points)
        self._state = (np.empty(0, np.int64), np.empty((_NROW, 0)))
        self._pending: list[tuple] = []
        self._pending_n = 0
        self.frames_integrated = 0
        self.has_amplitude = False
        self._tentative: VoxelFusion | None = None

    def integrate(self, points: np.ndarray, normals: np.ndarray, weights: np.ndarray | None = None,
                  tentative: np.ndarray | None = None, amplitude: np.ndarray | None = None) -> None:
        """Add one frame's points (n, 3) and normals (n, 3) in the map frame with weights (n,) and the
        ToF amplitude of each point (n,) where the frame has one.

        tentative (n,) bool marks points that passed only a relaxed filter: they are fused apart and
        enter the map (result) only in voxels no certain point reached and enough frames saw."""
        if tentative is not None and np.any(tentative):
            tentative = np.asarray(tentative, bool)
            if self._tentative is None:
                self._tentative = VoxelFusion(self.voxel, self.buffer_points)
            # np.compress: a boolean index of an (n, 3) array takes 3x its time
            self._tentative.integrate(np.compress(tentative, points, axis=0), np.compress(tentative, normals, axis=0),
                                      None if weights is None else weights[tentative],
                                      amplitude=None if amplitude is None else amplitude[tentative])
            keep = ~tentative
            points, normals = np.compress(keep, points, axis=0), np.compress(keep, normals, axis=0)
            weights = None if weights is None else weights[keep]
            amplitude = None if amplitude is None else amplitude[keep]
        self.frames_integrated += 1
        self.has_amplitude |= amplitude is not None
        points = np.asarray(points, dtype=np.float64)
        if points.shape[0] == 0:
            return
        normals = np.asarray(normals, dtype=np.float64)
        w = np.ones(points.shape[0]) if weights is None else np.asarray(weights, dtype=np.float64)
        uk, inv, _ = unique_voxels(voxel_keys(points, self.voxel))
        m = uk.shape[0]
        sums = np.zeros((_NROW, m))
        sums[_W] = np.bincount(inv, w, m)
        for i in range(3):
            sums[1 + i] = np.bincount(inv, points[:, i] * w, m)
            sums[4 + i] = np.bincount(inv, normals[:, i] * w, m)
        sums[_NP] = np.bincount(inv, None, m)
        sums[_NF] = 1.0     # one frame per voxel it reached
        if amplitude is not None:
            sums[_AS] = np.bincount(inv, np.asarray(amplitude, dtype=np.float64), m)
            sums[_AN] = sums[_NP]
        self._pending.append((uk, sums))
        self._pending_n += m
        if self._pending_n >= self.buffer_points:
            self._consolidate()

    def _consolidate(self) -> None:
        if not self._pending:
            return
        parts = [self._state] + self._pending
        self._state = _reduce(np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts], axis=1))
        self._pending, self._pending_n = [], 0

    @property
    def n_voxels(self) -> int:
        self._consolidate()
        return int(self._state[0].shape[0])

    def result(self, min_frames: int = 1, min_weight: float = 0.0, tentative_min_frames: int = 2) -> FusedMap:
        """The fused map: weighted mean position and normal per voxel seen by >= min_frames frames,
        plus tentative voxels seen by >= tentative_min_frames frames where no certain point fell
        (flagged in FusedMap.tentative)."""
        has_amplitude = self.has_amplitude or (self._tentative is not None and self._tentative.has_amplitude)
        out = self._result(min_frames, min_weight, has_amplitude)
        if self._tentative is None:
            return out
        t = self._tentative._result(max(min_frames, tentative_min_frames), min_weight, has_amplitude)
        new = ~isin_ints(voxel_keys(t.points, self.voxel), voxel_keys(out.points, self.voxel))
        t = t.subset(new)
        fields = ("points", "normals", "weights", "counts", "frames")
        return FusedMap(*[np.concatenate([getattr(out, a), getattr(t, a)]) for a in fields], self.voxel,
                        np.r_[np.zeros(len(out), bool), np.ones(len(t), bool)],
                        np.concatenate([out.amplitude, t.amplitude]) if has_amplitude else None)

    def _result(self, min_frames: int, min_weight: float, has_amplitude: bool) -> FusedMap:
        self._consolidate()
        s = self._state[1]
        s = s[:, (s[_NF] >= min_frames) & (s[_W] > max(min_weight, 0.0))]
        w = s[_W]
        p = np.ascontiguousarray(s[_WP].T) / w[:, None]
        wn = np.ascontiguousarray(s[_WN].T)
        n = wn / np.maximum(np.linalg.norm(wn, axis=1), 1e-12)[:, None]
        amp = None
        if has_amplitude:
            with np.errstate(invalid="ignore", divide="ignore"):
                amp = np.where(s[_AN] > 0, s[_AS] / s[_AN], np.nan)
        return FusedMap(p, n, w, s[_NP].astype(np.int64), s[_NF].astype(np.int64), self.voxel, amplitude=amp)


def fuse_clouds(clouds, voxel: float, min_frames: int = 1) -> FusedMap:
    """Fuse an iterable of (points, normals, weights) in the map frame."""
    f = VoxelFusion(voxel)
    for p, n, w in clouds:
        f.integrate(p, n, w)
    return f.result(min_frames=min_frames)


def free_space_votes(points: np.ndarray, frames, camera, tol_rel: float = 0.03, tol_abs: float = 0.05) -> np.ndarray:
    """How many frames looked through each point: (n, 3) map points -> (n,) int votes.

    frames: iterable of (depth_m (H, W), valid (H, W) bool, T_world_camera (4, 4)). A frame votes
    against a point that projects into it where every valid pixel of the 3x3 around it measured a
    surface farther away than the point (by max(tol_rel * depth, tol_abs)): its light passed through
    where the point is. Mixed pixels at a silhouette and multipath ghosts are seen from one viewpoint
    and looked through from the others; a real surface is not (the 3x3 minimum keeps thin structures
    such as a table leg from being voted away by a neighbour pixel that just missed them).
    """
    import cv2

    from scanmap.camera import project_points

    pts = np.asarray(points, dtype=np.float64)
    votes = np.zeros(len(pts), np.int32)
    if len(pts) == 0:
        return votes
    H, W = camera.height, camera.width
    kernel = np.ones((3, 3), np.uint8)
    for depth_m, valid, T_world_camera in frames:
        d = np.where(valid & np.isfinite(depth_m) & (depth_m > 0), depth_m, np.inf).astype(np.float32)
        d_min = cv2.erode(d, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0.0)
        T_cw = np.linalg.inv(T_world_camera)
        p_c = pts @ T_cw[:3, :3].T + T_cw[:3, 3]
        front = np.flatnonzero(p_c[:, 2] > 1e-9)    # project_points' in_front: the rest never votes
        uv, _ = project_points(camera, p_c[front])
        u = np.round(uv[:, 0]).astype(np.int64)
        v = np.round(uv[:, 1]).astype(np.int64)
        inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)
        i = front[inside]
        u, v = u[inside], v[inside]
        rng = np.linalg.norm(p_c[i], axis=1) if camera.depth == "radial" else p_c[i, 2]
        seen = d_min[v, u]
        through = np.isfinite(seen) & (seen > rng + np.maximum(tol_rel * rng, tol_abs))
        votes[i[through]] += 1
    return votes


def tsdf_mesh(frames, camera, voxel: float, trunc_voxels: float = 4.0, depth_max: float = 5.0,
              block_count: int = 40000):
    """TSDF mesh with open3d.t.geometry.VoxelBlockGrid (the legacy ScalableTSDFVolume is empty in 0.20).

    frames: iterable of (depth_m (H, W) float32 z- or radial depth as given by the camera model, T_world_camera (4, 4)).
    Returns an open3d.geometry.TriangleMesh (legacy) or raises ScanmapError when empty.
    """
    import open3d as o3d
    import open3d.core as o3c

    from scanmap.camera import radial_to_z

    device = o3c.Device("CPU:0")
    vbg = o3d.t.geometry.VoxelBlockGrid(attr_names=("tsdf", "weight"), attr_dtypes=(o3c.float32, o3c.float32),
                                        attr_channels=((1), (1)), voxel_size=voxel, block_resolution=8,
                                        block_count=block_count, device=device)
    K = o3c.Tensor(np.asarray(camera.K, dtype=np.float64))
    n_frames = 0
    for depth_m, T_world_camera in frames:
        n_frames += 1
        z = depth_m if camera.depth == "z" else radial_to_z(depth_m, camera)
        z = np.nan_to_num(np.asarray(z, dtype=np.float32), nan=0.0)
        depth = o3d.t.geometry.Image(o3c.Tensor(z))
        extr = o3c.Tensor(np.linalg.inv(T_world_camera))
        coords = vbg.compute_unique_block_coordinates(depth, K, extr, 1.0, depth_max, trunc_voxels)
        vbg.integrate(coords, depth, K, extr, 1.0, depth_max, trunc_voxels)
    try:
        # a surface seen by fewer frames than the default weight threshold (3) would vanish
        mesh = vbg.extract_triangle_mesh(weight_threshold=float(min(3, max(n_frames, 1)))).to_legacy()
    except RuntimeError as exc:  # Open3D raises on an empty extraction
        raise ScanmapError(f"TSDF mesh is empty ({n_frames} frames integrated): {str(exc).splitlines()[0][:80]}") from None
    if len(mesh.triangles) == 0:
        raise ScanmapError("TSDF mesh is empty (no depth integrated within range?)")
    mesh.compute_vertex_normals()
    return mesh


def _cell_planes(p: np.ndarray, w: np.ndarray, cell: float):
    """Weighted plane of every occupied cell's 3x3x3 cell neighbourhood.

    p (n, 3), w (n,) -> (cell keys (m,) sorted, inv (n,) cell of each point, centroid (m, 3), normal
    (m, 3), eigenvalues (m, 3) ascending, points in the neighbourhood (m,)). Linear in n: one
    sort and 27 lookups."""
    uk, inv, _ = unique_voxels(voxel_keys(p, cell))
    m = len(uk)
    S0 = np.bincount(inv, w, m)
    S1 = np.stack([np.bincount(inv, w * p[:, i], m) for i in range(3)], axis=1)
    pairs = [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)]
    S2 = np.stack([np.bincount(inv, w * p[:, i] * p[:, j], m) for i, j in pairs], axis=1)
    C = np.bincount(inv, None, m)
    # one table of the cells' sums, so each of the 27 lookups is one gather; a cell the lookup misses adds
    # 0.0, which leaves every sum as it was (the sums start at +0.0 and never become -0.0)
    table = np.concatenate([S0[:, None], S1, S2, C[:, None]], axis=1)
    A = np.zeros((m, 11))
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            for dz in (-1, 0, 1):
                # the fields' indices lie 2 from their ends (voxel_keys): adding to the key carries into no other field
                nk = uk + ((dx << (2 * _BITS)) + (dy << _BITS) + dz)
                pos = np.minimum(np.searchsorted(uk, nk), m - 1)
                A += np.where((uk[pos] == nk)[:, None], table[pos], 0.0)
    A0, A1, A2, AC = A[:, 0], A[:, 1:4], A[:, 4:10], A[:, 10]
    c = A1 / A0[:, None]
    cov = np.empty((m, 3, 3))
    for k, (i, j) in enumerate(pairs):
        cov[:, i, j] = cov[:, j, i] = A2[:, k] / A0 - c[:, i] * c[:, j]
    vals, vecs = np.linalg.eigh(cov)
    return uk, inv, c, vecs[:, :, 0], vals, AC


def _orientation_class(normals: np.ndarray) -> np.ndarray:
    """(n, 3) unit normals -> (n,) int in 0..5: the signed axis the normal is closest to."""
    a = np.argmax(np.abs(normals), axis=1)
    return 2 * a + (np.take_along_axis(normals, a[:, None], 1)[:, 0] < 0)


def project_to_surface_grid(fused: FusedMap, cell: float, max_shift: float = 0.03,
                            max_curvature: float = 1.0, drop_beyond: float | None = None,
                            sigma_1m: float = 0.004, tentative_drop: float | None = None,
                            split_orientations: bool = True, min_face_points: int = 6,
                            face_min_frames: int = 2) -> FusedMap:
    """Grid version of project_to_surface, linear in the number of points (no k-NN queries).

    Points are binned into cells of `cell` metres; for every occupied cell the weighted centroid and
    covariance over its 3x3x3 cell neighbourhood give a plane (smallest eigenvector), and the cell's
    points are moved onto it along that normal (at most max_shift).

    split_orientations: neighbourhoods hold only points facing the same way (normals binned by their
    closest signed axis). A 5 cm table leg or a 4 cm table top has several faces in one neighbourhood;
    a plane through all of them is the dominant face's, and the other faces' points sit centimetres
    off it: they were pulled onto it or dropped as noise. A point whose own-orientation neighbourhood
    has fewer than min_face_points points is judged against the mixed neighbourhood instead (a lone
    stray point must not escape the outlier test by having an odd normal).
    """
    p = fused.points
    if len(p) < 10:
        return fused
    w = fused.weights
    _, inv, c, n_cell, vals, _ = _cell_planes(p, w, cell)
    # not a plane (an edge or a corner): leave the cell's points where the voxel means put them
    curved = (vals[:, 0] > max_curvature * np.maximum(vals[:, 1], 1e-12))[inv]
    c_pt, n_pt = c[inv], n_cell[inv]
    d_mixed = np.abs(np.einsum("nc,nc->n", p - c_pt, n_pt))
    t = fused.tentative
    t_ok = None
    if tentative_drop is not None and t is not None:
        # tentative points are judged against the plane of the certain points around them: where
        # mixed pixels make up a neighbourhood, the plane through it is theirs (a veil along the rays)
        t_ok = np.zeros(len(p), bool)
        cert, ti = np.flatnonzero(~t), np.flatnonzero(t)
        if len(cert) >= min_face_points and len(ti):
            keys_c, _, c_c, n_c, _, cnt_c = _cell_planes(p[cert], w[cert], cell)
            kt = voxel_keys(p[ti], cell)
            pos = np.minimum(np.searchsorted(keys_c, kt), len(keys_c) - 1)
            hit = keys_c[pos] == kt
            j = pos[hit]
            dist = np.abs(np.einsum("nc,nc->n", p[ti[hit]] - c_c[j], n_c[j]))
            t_ok[ti[hit]] = (cnt_c[j] >= min_face_points) & (dist <= tentative_drop)
    if split_orientations:
        cls = _orientation_class(fused.normals)
        for k in np.flatnonzero(np.bincount(cls, minlength=6)):     # np.unique(cls) (6 classes), without a hash
            sel = np.flatnonzero(cls == k)
            if len(sel) < min_face_points:
                continue
            _, inv_k, c_k, n_k, vals_k, cnt_k = _cell_planes(p[sel], w[sel], cell)
            ok = (cnt_k >= min_face_points)[inv_k]
            s = sel[ok]
            c_pt[s], n_pt[s] = c_k[inv_k[ok]], n_k[inv_k[ok]]
            curved[s] = (vals_k[:, 0] > max_curvature * np.maximum(vals_k[:, 1], 1e-12))[inv_k[ok]]
    sgn = np.sign(np.einsum("nc,nc->n", n_pt, fused.normals))
    sgn[sgn == 0] = 1
    n_pt = n_pt * sgn[:, None]
    d = np.einsum("nc,nc->n", p - c_pt, n_pt)
    d[curved] = 0.0
    n_pt[curved] = fused.normals[curved]
    if drop_beyond is None:
        ok = np.ones(len(p), bool)
    else:
        # a voxel's own noise: sigma_1m / sqrt(sum of its points' weights cos/r^2); far, grazing
        # surfaces are noisy but real, so the threshold grows with it
        sigma = sigma_1m / np.sqrt(np.maximum(fused.weights, 1e-9))
        limit = np.maximum(drop_beyond, 3.0 * sigma)
        ok = np.abs(d) <= limit
        if split_orientations and face_min_frames > 1:
            # a point on its own face's plane but off the mixed neighbourhood's: a narrow face (a
            # table leg's side) or a veil of mixed pixels hanging off a silhouette, which has normals
            # of its own too. A veil moves with the viewpoint; a face is seen again from the next one.
            ok &= (d_mixed <= limit) | (fused.frames >= face_min_frames)
    if t_ok is not None:
        # tentative points stay only on a planar neighbourhood (not at an edge, where mixed pixels are),
        # close to its plane and to the certain points' plane
        ok &= ~t | (~curved & (np.abs(d) <= tentative_drop) & t_ok)
    d = np.clip(d, -max_shift, max_shift)
    out = fused.moved(p - d[:, None] * n_pt, n_pt)
    if not ok.all():
        out = out.subset(ok)
    return out


def denoise(fused: FusedMap, cells, drop_beyond: float | None = None,
            tentative_drop: float | None = None) -> FusedMap:
    """Surface projection passes (project_to_surface_grid), coarse to fine; outliers dropped in the first
    (tentative points further than tentative_drop off the local plane, or at an edge, too)."""
    for i, c in enumerate(cells):
        fused = project_to_surface_grid(fused, c, drop_beyond=drop_beyond if i == 0 else None,
                                        tentative_drop=tentative_drop if i == 0 else None)
    return fused
