"""scanmap.arrays: the same results as numpy's set operations."""
import numpy as np
import pytest

from scanmap.arrays import isin_ints, unique_ints, unique_rows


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


@pytest.mark.parametrize("n, scale", [(0, 1.0), (1, 1.0), (2, 0.001), (5000, 0.05), (20000, 2.0), (3000, 1500.0)])
def test_unique_inverse_and_voxels_equal_numpy(n, scale):
    """The same distinct values, inverse and counts (values and dtypes) as np.unique, on voxel keys of
    clustered points (many repeats) and spread ones, and on plain integers of a range too wide to pack."""
    from pipelines.fusion import unique_voxels, voxel_keys

    from scanmap.arrays import unique_inverse

    rng = np.random.default_rng(n)
    keys = voxel_keys(rng.normal(size=(n, 3)) * scale, 0.01)
    wide = rng.integers(-2 ** 62, 2 ** 62, n, dtype=np.int64)
    runs = np.repeat(keys, rng.integers(1, 5, n))        # runs of equal keys, as an organised frame's
    for got, a in ((unique_voxels(keys), keys), (unique_inverse(keys), keys), (unique_inverse(wide), wide),
                   (unique_inverse(keys[::-1] % 97), keys[::-1] % 97), (unique_voxels(runs), runs),
                   (unique_inverse(np.repeat(wide, 3)), np.repeat(wide, 3))):
        want = np.unique(a, return_inverse=True, return_counts=True)
        for g, w in zip(got, want):
            assert g.dtype == w.dtype and g.shape == w.shape and np.array_equal(g, w)


def test_isin_ints_equals_numpy():
    rng = np.random.default_rng(5)
    for n, m, hi in ((0, 5, 10), (5, 0, 10), (1000, 300, 2000), (20000, 50000, 2 ** 62)):
        a, b = rng.integers(-hi, hi, n), rng.integers(-hi, hi, m)
        if n and m:
            a[: n // 4] = b[rng.integers(0, m, n // 4)]          # some members
        assert np.array_equal(isin_ints(a, b), np.isin(a, b))
    a2 = rng.integers(0, 50, (7, 9))
    assert np.array_equal(isin_ints(a2, [3, 7, 49]), np.isin(a2, [3, 7, 49]))
