"""project_to_surface (registration's denoised ICP target): the sparse-product sums equal the plain
gathered (n, k, 3) sums, and a noisy slab is pulled onto its plane."""
import numpy as np

from pipelines.fusion import FusedMap, project_to_surface


def _reference(fused: FusedMap, k: int = 24, max_shift: float = 0.03):
    """The neighbourhood sums written with (n, k, 3) gathers and einsums (the earlier implementation)."""
    from scipy.spatial import cKDTree

    _, nb = cKDTree(fused.points).query(fused.points, k=k)
    w = fused.weights[nb]
    c = np.einsum("nk,nkc->nc", w, fused.points[nb]) / w.sum(axis=1, keepdims=True)
    nbn = fused.normals[nb]
    n = np.einsum("nk,nkc->nc", w * np.sign(np.einsum("nkc,nc->nk", nbn, fused.normals)), nbn)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    d = np.clip(np.einsum("nc,nc->n", fused.points - c, n), -max_shift, max_shift)
    return fused.points - d[:, None] * n, n


def _slab(n: int = 4000, noise: float = 0.004, seed: int = 3) -> FusedMap:
    rng = np.random.default_rng(seed)
    p = np.c_[rng.uniform(0, 1, (n, 2)), rng.normal(0, noise, n)]
    nrm = np.c_[rng.normal(0, 0.2, (n, 2)), np.ones(n)]
    nrm *= rng.choice([-1.0, 1.0], n)[:, None]          # either orientation: the average is sign-consistent
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    ones = np.ones(n, np.int64)
    return FusedMap(p, nrm, rng.uniform(0.2, 3.0, n), ones, ones, 0.01)


def test_equals_the_gathered_sums():
    fused = _slab()
    out = project_to_surface(fused)
    p_ref, n_ref = _reference(fused)
    assert np.abs(out.points - p_ref).max() < 1e-12
    assert np.abs(out.normals - n_ref).max() < 1e-12
    assert out.weights is fused.weights and len(out) == len(fused)


def test_blocks_of_rows_give_the_same_result():
    fused = _slab(n=3000)
    whole = project_to_surface(fused, block=10 ** 6)
    for block in (97, 1000, 2999):
        out = project_to_surface(fused, block=block)
        assert np.array_equal(out.points, whole.points) and np.array_equal(out.normals, whole.normals)


def test_pulls_a_noisy_slab_onto_its_plane():
    fused = _slab()
    out = project_to_surface(fused)
    assert np.std(out.points[:, 2]) < 0.4 * np.std(fused.points[:, 2])
    assert np.all(np.abs(out.normals[:, 2]) > 0.95)


def test_fewer_points_than_neighbours_is_unchanged():
    fused = _slab(n=10)
    assert project_to_surface(fused, k=24) is fused
