"""A tipped crate (a box turned about a random axis, resting on a corner) gets the box of its faces'
frame (pipelines/obstacles/orient.py), not the gravity-aligned box that holds twice its volume."""
import numpy as np
from scipy.spatial.transform import Rotation

from pipelines.obstacles.cover import merge_stacked
from pipelines.obstacles.orient import face_frame
from pipelines.obstacles.pieces import box_from, refit_oriented
from scanmap.config import ObstaclesConfig


def _tipped_box(rng, size, R, n=30000):
    """Points and outward normals on the faces of a box of `size` turned by R, resting on its lowest
    corner at the origin's floor, the three faces that look up seen (what a camera above sees)."""
    size = np.asarray(size, float)
    face = rng.integers(0, 6, 4 * n)
    ax, sign = face % 3, np.where(face < 3, -1.0, 1.0)
    local = rng.uniform(-0.5, 0.5, (4 * n, 3)) * size
    local[np.arange(len(face)), ax] = sign * 0.5 * size[ax]
    nrm = np.zeros_like(local)
    nrm[np.arange(len(face)), ax] = sign
    p, nrm = local @ R.T, nrm @ R.T
    up = nrm[:, 2] > 0.05
    corners = np.array([[a, b, c] for a in (-.5, .5) for b in (-.5, .5) for c in (-.5, .5)]) * size @ R.T
    p[:, 2] -= corners[:, 2].min()
    return p[up][:n], nrm[up][:n]


def test_face_frame_of_a_turned_box():
    rng = np.random.default_rng(1)
    R = Rotation.from_euler("xyz", [30, 20, 50], degrees=True).as_matrix()
    _, nrm = _tipped_box(rng, [0.5, 0.4, 0.3], R)
    F = face_frame(nrm + rng.normal(0, 0.03, nrm.shape))
    assert F is not None
    assert np.all(np.abs(F.T @ R).max(axis=0) > np.cos(np.radians(2)))     # each edge found within 2 deg
    assert face_frame(rng.normal(size=(2000, 3))) is None                   # a ball of normals: no box


def test_a_tipped_crate_gets_its_own_box():
    """Its points' principal axes are not its edges (the robust OBB holds more than the
    gravity-aligned box); the frame of its faces is. Stack-merged slices of it (z_runs cuts a tipped
    crate where its footprint changes) are refitted on all their points."""
    rng = np.random.default_rng(2)
    size = np.array([0.6, 0.45, 0.35])
    R = Rotation.from_euler("xyz", [35, 25, 10], degrees=True).as_matrix()
    p, n = _tipped_box(rng, size, R, n=8000)
    cfg = ObstaclesConfig()
    box = box_from(p, cfg, n, np.arange(len(p)))
    assert box.kind == "oriented" and box.volume < 1.1 * np.prod(size), (box.kind, box.size)
    assert box.contains(p, 1e-6).all()
    assert box_from(p, ObstaclesConfig(oriented_faces=False), n).volume > 1.5 * box.volume
    lower, upper = (np.flatnonzero(s) for s in (p[:, 2] < 0.3, p[:, 2] >= 0.3))
    slices = [box_from(p[i], ObstaclesConfig(allow_oriented=False), n[i], i) for i in (lower, upper)]
    merged = merge_stacked(slices, ObstaclesConfig(merge_gain=5.0))
    assert len(merged) == 1 and merged[0].kind == "yaw"
    refit = refit_oriented(merged, slices, p, n, cfg)
    assert refit[0].kind == "oriented" and refit[0].volume < 1.1 * np.prod(size)
    assert refit_oriented(slices, slices, p, n, cfg) == slices      # what merge_stacked did not make stays
