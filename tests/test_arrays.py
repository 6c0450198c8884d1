"""scanmap.arrays: the same results as numpy's set operations."""
import numpy as np
import pytest

from scanmap.arrays import unique_ints, unique_rows


@pytest.mark.parametrize("n, lo, hi", [(0, 0, 1), (1, 0, 1), (7, -2, 2), (20000, -300, 300), (5000, 0, 40),
                                       (3000, -2 ** 40, 2 ** 40), (3000, -2 ** 62, 2 ** 62)])
def test_unique_rows_and_ints_equal_numpy(n, lo, hi):
    rng = np.random.default_rng(n)
    cells = rng.integers(lo, hi, (n, 3), dtype=np.int64)
    if n > 10:
        cells[: n // 3] = cells[n // 3: 2 * (n // 3)]        # repeated rows
    got, want = unique_rows(cells), np.unique(cells, axis=0)
    assert got.dtype == np.int64 and got.shape == want.shape and np.array_equal(got, want)
    flat = cells.ravel()
    assert np.array_equal(unique_ints(flat), np.unique(flat))
    assert np.array_equal(unique_ints(flat.astype(np.int32) if hi < 2 ** 31 else flat),
                          np.unique(flat.astype(np.int32) if hi < 2 ** 31 else flat))
