"""grid_normals at a subset of pixels (what frame_to_cloud computes for the tentative pixels) equals the
whole grid's normals there, bit for bit."""
import numpy as np
import pytest

from pipelines.clouds import grid_normals


@pytest.mark.parametrize("step, smooth", [(1, 0), (1, 2), (2, 1)])
def test_normals_at_pixels_equal_the_whole_grid(step, smooth):
    rng = np.random.default_rng(5)
    H, W = 48, 64
    v, u = np.mgrid[0:H, 0:W].astype(np.float32)
    z = 1.5 + 0.01 * u + 0.3 * np.sin(v / 7.0) + rng.normal(0, 0.002, (H, W))
    P = np.stack([(u - W / 2) / 60 * z, (v - H / 2) / 60 * z, z], axis=-1).astype(np.float32)
    mask = rng.random((H, W)) > 0.2          # holes: one-sided and missing differences
    mask[:, :3] = False
    at = mask & (rng.random((H, W)) > 0.6)
    at[0, 5] = at[H - 1, W - 1] = True       # the image border, one of them outside the mask
    n_all, ok_all = grid_normals(P, mask, step, smooth)
    n_at, ok_at = grid_normals(P, mask, step, smooth, at=at)
    assert n_at.shape == (at.sum(), 3) and n_at.dtype == np.float32
    assert np.array_equal(n_at, n_all[at], equal_nan=True)
    assert np.array_equal(ok_at, ok_all[at])
    assert ok_at.sum() > 0.5 * len(ok_at)
