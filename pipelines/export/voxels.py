"""Voxel occupancy as ``obstacles.binvox`` (Patrick Min's binvox format, read by binvox/viewvox,
trimesh and many planners' loaders): for planners without OctoMap.

A cubic grid of dim^3 cells of size `resolution` whose corner is `translate`; the data is run-length
encoded (value, count <= 255) pairs with y running fastest, then z, then x. The runs are made from
the sorted occupied cells directly, so no dense grid is ever held; the grid's size is checked
against max_dim before anything is written.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from scanmap.arrays import unique_rows
from scanmap.errors import ScanmapError


def _runs(values: np.ndarray, lengths: np.ndarray) -> bytes:
    """binvox RLE bytes of runs (value (r,) 0/1, length (r,) >= 1), each cut into pieces of <= 255."""
    pieces = (lengths + 254) // 255
    v = np.repeat(values, pieces)
    n = np.full(len(v), 255, np.int64)
    last = np.cumsum(pieces) - 1
    n[last] = lengths - 255 * (pieces - 1)
    return np.column_stack([v, n]).astype(np.uint8).tobytes()


def binvox_bytes(cells: np.ndarray, resolution: float, max_dim: int = 2048) -> bytes:
    """The binvox file of occupied cells (n, 3) int (cell = floor(p / resolution))."""
    cells = unique_rows(cells)
    if not len(cells):
        raise ScanmapError("no occupied cells to write as voxels")
    lo = cells.min(axis=0)
    dim = int((cells.max(axis=0) - lo).max()) + 1
    if dim > max_dim:
        raise ScanmapError(f"voxel grid of {dim}^3 cells at {resolution} m exceeds {max_dim}^3: "
                           "crop the map (--crop) or choose a coarser resolution")
    x, y, z = (cells - lo).T
    lin = np.sort(x * dim * dim + z * dim + y)
    # runs: alternate empty gaps and occupied stretches over [0, dim^3)
    brk = np.flatnonzero(np.diff(lin) > 1)
    starts = np.r_[lin[0], lin[brk + 1]]
    ends = np.r_[lin[brk], lin[-1]] + 1
    gaps = np.r_[starts[0], starts[1:] - ends[:-1]]
    tail = dim ** 3 - ends[-1]
    values = np.column_stack([np.zeros(len(starts), np.int64), np.ones(len(starts), np.int64)]).ravel()
    lengths = np.column_stack([gaps, ends - starts]).ravel()
    values, lengths = np.r_[values, 0], np.r_[lengths, tail]
    keep = lengths > 0
    t = lo * resolution
    header = (f"#binvox 1\ndim {dim} {dim} {dim}\ntranslate {t[0]:.6f} {t[1]:.6f} {t[2]:.6f}\n"
              f"scale {dim * resolution:.6f}\ndata\n").encode()
    return header + _runs(values[keep], lengths[keep])


def export_binvox(path: str | Path, cells: np.ndarray, resolution: float, max_dim: int = 2048) -> Path:
    """Write obstacles.binvox (via a temporary name, renamed when complete)."""
    path = Path(path)
    data = binvox_bytes(cells, resolution, max_dim)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)
    return path


def load_binvox_cells(path: str | Path) -> tuple[np.ndarray, np.ndarray, float]:
    """(occupied cell centres (n, 3) m, (n, 3) grid indices x y z, cell size m) of a binvox file."""
    data = Path(path).read_bytes()
    head_end = data.index(b"data\n") + 5
    head = dict(line.split(" ", 1) for line in data[:head_end].decode().splitlines()[1:-1])
    dims = np.array(head["dim"].split(), int)
    t = np.array(head["translate"].split(), float)
    scale = float(head["scale"])
    rle = np.frombuffer(data[head_end:], np.uint8).reshape(-1, 2)
    ends = np.cumsum(rle[:, 1].astype(np.int64))
    starts = ends - rle[:, 1]
    occ = rle[:, 0] == 1
    lin = np.concatenate([np.arange(a, b) for a, b in zip(starts[occ], ends[occ])]) if occ.any() else np.zeros(0, int)
    d = int(dims[0])
    x, rem = np.divmod(lin, d * d)
    z, y = np.divmod(rem, d)
    idx = np.column_stack([x, y, z])
    res = scale / d
    return t + (idx + 0.5) * res, idx, res
