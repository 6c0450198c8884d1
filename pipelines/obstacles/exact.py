"""Exact volumes of unions of gravity-aligned boxes, where a lattice's cells would miscount a gap
thinner than a cell (regroup.py checks its moves with them).

Between two consecutive heights of the boxes' bottom and top faces every box spans the whole slab or
none of it, so the union is the sum over slabs of the union of the spanning boxes' footprints (a
polygon union, shapely) times the slab's thickness. Boxes at any yaw, no lattice, no tolerance.
"""
from __future__ import annotations

import numpy as np
import shapely

from .boxes import Box


def upright(b: Box) -> bool:
    """Whether box b is gravity-aligned (a yaw about z only)."""
    return abs(float(b.T[2, 2])) > 1 - 1e-9


def union_volume_exact(boxes: list[Box]) -> float:
    """Volume (m3) of the union of gravity-aligned boxes (the module's docstring)."""
    if not boxes:
        return 0.0
    z = np.array([b.z_range for b in boxes])                          # (n, 2)
    feet = shapely.polygons(np.stack([b.corners_xy() for b in boxes]))
    cuts = np.unique(z)
    mid = 0.5 * (cuts[:-1] + cuts[1:])
    spans = (z[:, :1] <= mid[None]) & (z[:, 1:] >= mid[None])          # (n, slabs)
    vol, last, area = 0.0, None, 0.0
    for s in range(len(mid)):
        on = spans[:, s]
        if last is None or not np.array_equal(on, last):          # a slab like the last keeps its area
            area = float(shapely.union_all(feet[on]).area) if on.any() else 0.0
            last = on
        vol += area * float(cuts[s + 1] - cuts[s])
    return vol


def _bounds(boxes: list[Box]) -> tuple[np.ndarray, np.ndarray]:
    c = np.stack([b.corners() for b in boxes])
    return c.min(axis=1), c.max(axis=1)


def union_change_exact(removed: list[Box], added: list[Box], others: list[Box]) -> float | None:
    """The exact change (m3) of the union of others + removed when removed is replaced by added:
    V(others + added) - V(others + removed); only the other boxes whose bounds touch a removed or
    added box count (the rest add alike to both). None where a box that counts is not gravity-aligned."""
    moved = removed + added
    if not moved:
        return 0.0
    lo, hi = _bounds(moved)
    near = []
    if others:
        olo, ohi = _bounds(others)
        touch = np.any(np.all((olo[:, None] <= hi[None]) & (ohi[:, None] >= lo[None]), axis=2), axis=1)
        near = [b for b, t in zip(others, touch) if t]
    if not all(upright(b) for b in moved + near):
        return None
    return union_volume_exact(near + added) - union_volume_exact(near + removed)
