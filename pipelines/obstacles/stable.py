"""Random choices that a second session of the same cell repeats: subsets and RANSAC draws keyed to
where a point is (a hash of its grid cell), not to its index in the map.

Drawn by index (numpy's rng.choice), one point more or less anywhere in the map shifts every later
index, and the sample, the triples and hence the planes found are all new. Drawn by the hash of each
point's cell, a point missing from one session removes only itself from the draw, and a point moved
by a millimetre changes its draw only where it crosses a cell boundary.
"""
from __future__ import annotations

import numpy as np

HASH_CELL = 0.02          # m: the cell a point's hash is taken from

_M1, _M2, _GOLD = np.uint64(0xBF58476D1CE4E5B9), np.uint64(0x94D049BB133111EB), np.uint64(0x9E3779B97F4A7C15)


def mix(x: np.ndarray, salt: int = 0) -> np.ndarray:
    """(n,) uint64 SplitMix64 finaliser of x (n,) uint64 (salted): well spread, the same on every machine."""
    with np.errstate(over="ignore"):
        z = x.astype(np.uint64) + _GOLD * np.uint64(salt + 1)
        z = (z ^ (z >> np.uint64(30))) * _M1
        z = (z ^ (z >> np.uint64(27))) * _M2
        return z ^ (z >> np.uint64(31))


def point_hashes(points: np.ndarray, cell: float = HASH_CELL) -> np.ndarray:
    """(n,) uint64 hash of the grid cell (cell, m) each point (n, 3) lies in."""
    o = np.floor(np.asarray(points, float) / cell).astype(np.int64) + (1 << 20)
    keys = (o[:, 0] << 42) | (o[:, 1] << 21) | o[:, 2]
    return mix(keys.view(np.uint64))


def subset(hashes: np.ndarray, k: int, salt: int = 0) -> np.ndarray:
    """(min(k, n),) sorted indices of the k points whose salted hashes (n,) are smallest."""
    if k >= len(hashes):
        return np.arange(len(hashes))
    h = mix(hashes, salt)
    return np.sort(np.argpartition(h, k - 1)[:k])


def draws(hashes: np.ndarray, count: int, salt: int = 0) -> np.ndarray:
    """(count,) indices into hashes (n,), -1 where a draw found no point: draw t is the point of least
    salted hash among those whose hash falls into bucket t. Where there are fewer than 2 * count
    points, several rounds of buckets (other salts) draw points more than once, as with replacement."""
    n = len(hashes)
    if n == 0 or count <= 0:
        return np.full(max(count, 0), -1, np.int64)
    rounds = max(1, -(-2 * count // n))
    per = -(-count // rounds)
    out = []
    for r in range(rounds):
        h = mix(hashes, (salt + 1) * 7919 + r)
        b = (h % np.uint64(per)).astype(np.int64)
        order = np.lexsort((h, b))
        bs = b[order]
        first = np.flatnonzero(np.r_[True, bs[1:] != bs[:-1]])
        pick = np.full(per, -1, np.int64)
        pick[bs[first]] = order[first]
        out.append(pick)
    return np.concatenate(out)[:count]
