"""Set operations on integer arrays with the results of numpy's, at the cost of one sort.

numpy 2.4's ``np.unique`` without return_index/inverse/counts hashes, and on this project's
machines that takes ~200 ms for 300k int64 (a sort and a comparison take 3 ms); with ``axis=0`` it
sorts rows as structured values (~0.3 s for 200k cells). The voxel exports call them on every
occupied cell.
"""
from __future__ import annotations

import numpy as np


def unique_ints(a: np.ndarray) -> np.ndarray:
    """np.unique(a) of an integer array (flattened): its distinct values (m,), ascending."""
    s = np.sort(np.asarray(a).ravel())
    if s.size == 0:
        return s
    first = np.empty(s.size, bool)
    first[0] = True
    np.not_equal(s[1:], s[:-1], out=first[1:])
    return s[first]


def isin_ints(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """np.isin(a, b) of integer arrays: (a.shape) bool, through one sort of b and a binary search
    (np.isin's sort path runs the slow plain np.unique on both)."""
    a = np.asarray(a)
    s = np.sort(np.asarray(b).ravel())
    if s.size == 0:
        return np.zeros(a.shape, bool)
    pos = np.minimum(np.searchsorted(s, a), s.size - 1)
    return s[pos] == a


def unique_rows(cells: np.ndarray) -> np.ndarray:
    """np.unique(cells, axis=0) of (n, 3) integer cells: the distinct rows, lexicographically ascending,
    through one int64 key a row (the box of the cells as a mixed-radix number: the same order)."""
    cells = np.asarray(cells, np.int64).reshape(-1, 3)
    if len(cells) == 0:
        return cells
    lo = cells.min(axis=0)
    span = cells.max(axis=0) - lo + 1
    if float(span[0]) * float(span[1]) * float(span[2]) >= 2.0 ** 62:
        return np.unique(cells, axis=0)
    key = unique_ints(((cells[:, 0] - lo[0]) * span[1] + (cells[:, 1] - lo[1])) * span[2] + (cells[:, 2] - lo[2]))
    i, rest = np.divmod(key, span[1] * span[2])
    j, k = np.divmod(rest, span[2])
    return np.stack([i, j, k], axis=1) + lo


def unique_inverse(a: np.ndarray, key=None):
    """np.unique(a, return_inverse=True, return_counts=True) of an integer array a (flattened, n):
    (distinct values (m,) ascending, inverse (n,) intp, counts (m,) intp), the same arrays, through one
    np.sort of ``key << b | index`` (b bits hold an index) instead of np.unique's argsort (~3x faster),
    of the first elements of runs of equal values only where there are many.

    key: a function of values (k,) -> (k,) int64 >= 0, an order-preserving renumbering with a smaller
    range (voxel keys renumbered over their box, say); default a - a.min(). Where the renumbered values
    and the index bits do not fit in 63 bits, np.unique."""
    a = np.asarray(a).ravel()
    n = a.size
    if n > 64:
        # runs of equal neighbours (an organised frame's pixels in raster order put 2-3 in a voxel, a map's
        # points in key order their whole cell): only each run's first element is sorted
        head = np.empty(n, bool)
        head[0] = True
        np.not_equal(a[1:], a[:-1], out=head[1:])
        h = np.flatnonzero(head)
        if len(h) <= 0.75 * n:
            uk, inv_h, _ = unique_inverse(a[h], key)
            runs = np.diff(np.append(h, n))
            return uk, np.repeat(inv_h, runs), np.bincount(inv_h, runs, len(uk)).astype(np.intp)
    b = max(1, (n - 1).bit_length())
    r = None
    if n and key is not None:
        r = np.asarray(key(a), np.int64)
    elif n and int(a.max()) - int(a.min()) < 1 << (63 - b):
        r = a.astype(np.int64) - a.min()
    if r is None or int(r.max()) >= 1 << (63 - b):
        return np.unique(a, return_inverse=True, return_counts=True)
    packed = np.sort((r << b) | np.arange(n, dtype=np.int64))
    order = packed & ((1 << b) - 1)
    packed >>= b
    first = np.empty(n, bool)
    first[0] = True
    np.not_equal(packed[1:], packed[:-1], out=first[1:])
    starts = np.flatnonzero(first)
    inv = np.empty(n, np.intp)
    inv[order] = np.cumsum(first) - 1
    return a[order[starts]], inv, np.diff(np.append(starts, n))
