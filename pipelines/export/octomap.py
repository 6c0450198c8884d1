"""OctoMap ``obstacles.bt`` (the binary tree MoveIt's octomap server and octovis load) through
octomap-python (pip extra ``octomap``).

The occupied leaves are exactly the cells (at `resolution`) of the occupied map points; free space
is what the rays from the cameras to those points passed through. OctoMap's grid is the same as
``floor(p / resolution)`` cells, so a cell key here is an OctoMap key minus 2^15.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from scanmap.arrays import unique_rows
from scanmap.errors import ScanmapError


def _octomap():
    try:
        import octomap
    except ImportError:
        raise ScanmapError("obstacles.bt needs octomap-python (pip install 'scanmap[octomap]')") from None
    return octomap


def occupancy_tree(occupied: np.ndarray, origins: np.ndarray | None, origin_of: np.ndarray | None,
                   resolution: float):
    """octomap.OcTree of occupied points (n, 3); rays from origins (k, 3) (origin_of (n,) int: which
    origin saw each point) mark free space. Occupied cells stay occupied whatever rays crossed them."""
    octomap = _octomap()
    tree = octomap.OcTree(float(resolution))
    # rays end at cell centres: a point on a cell boundary would fall on either side in OctoMap's
    # float32 keys
    cells = np.floor(np.asarray(occupied, dtype=float) / resolution).astype(np.int64)
    if origins is not None and origin_of is not None and len(cells):
        order = np.argsort(origin_of, kind="stable")
        bounds = np.searchsorted(origin_of[order], np.arange(len(origins) + 1))
        for k in np.flatnonzero(np.diff(bounds)):
            ends = (unique_rows(cells[order[bounds[k]:bounds[k + 1]]]) + 0.5) * resolution
            tree.insertPointCloud(np.ascontiguousarray(ends), np.asarray(origins[k], float), lazy_eval=True)
    centres = (unique_rows(cells) + 0.5) * resolution
    for _ in range(6):   # from the clamping minimum to past the occupancy threshold
        tree.updateNodes(centres, True, True)
    tree.updateInnerOccupancy()
    return tree


def export_octomap(path: str | Path, occupied: np.ndarray, origins: np.ndarray | None = None,
                   origin_of: np.ndarray | None = None, resolution: float = 0.02) -> Path:
    """Write ``obstacles.bt`` (via a temporary name, renamed when complete); returns the path."""
    path = Path(path)
    tree = occupancy_tree(occupied, origins, origin_of, resolution)
    tmp = path.with_name(path.name + ".tmp")
    if not tree.writeBinary(str(tmp).encode()):
        raise ScanmapError(f"octomap could not write {tmp}")
    tmp.replace(path)
    return path


def load_octomap(path: str | Path) -> tuple[np.ndarray, np.ndarray, float]:
    """(occupied leaf centres (n, 3), free leaf centres (m, 3), resolution) of a .bt file.
    Leaves are at the finest depth only if not pruned: a pruned leaf stands for 8^k cells."""
    octomap = _octomap()
    tree = octomap.OcTree(0.1)
    if not tree.readBinary(str(path).encode()):
        raise ScanmapError(f"{path} is not an OctoMap binary tree")
    occ, free = tree.extractPointCloud()
    return np.asarray(occ), np.asarray(free), float(tree.getResolution())


def occupied_cells(path: str | Path) -> np.ndarray:
    """(n, 3) int cells (floor(p / resolution)) of the occupied space of a .bt file, pruned leaves expanded."""
    octomap = _octomap()
    tree = octomap.OcTree(0.1)
    if not tree.readBinary(str(path).encode()):
        raise ScanmapError(f"{path} is not an OctoMap binary tree")
    res = float(tree.getResolution())
    cells = []
    for leaf in tree.begin_leafs():
        if not tree.isNodeOccupied(leaf):
            continue
        c, size = np.asarray(leaf.getCoordinate()), float(leaf.getSize())
        n = max(1, int(round(size / res)))
        lo = np.floor((c - 0.5 * size) / res + 0.5).astype(np.int64)
        g = np.stack(np.meshgrid(*[np.arange(n)] * 3, indexing="ij"), -1).reshape(-1, 3)
        cells.append(lo + g)
    return np.concatenate(cells) if cells else np.zeros((0, 3), np.int64)
