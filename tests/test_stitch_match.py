"""Dense descriptor matching equals a plain brute-force ratio test with the mutual check."""
import numpy as np

from pipelines.stitching.features import Features, match_features


def _brute(da: np.ndarray, db: np.ndarray, ratio: float) -> set:
    d = np.sqrt(((da[:, None, :].astype(np.int64) - db[None, :, :]) ** 2).sum(-1))
    out = set()
    for i, row in enumerate(d):
        j1, j2 = np.argsort(row, kind="stable")[:2]
        if row[j1] < ratio * row[j2] and np.argmin(d[:, j1]) == i:
            out.add((i, int(j1)))
    return out


def test_dense_matching_equals_brute_force():
    rng = np.random.default_rng(5)
    base = rng.integers(0, 255, (260, 128))
    da = np.clip(base[:200] + rng.integers(-20, 21, (200, 128)), 0, 255).astype(np.uint8)
    db = np.clip(base[60:] + rng.integers(-20, 21, (200, 128)), 0, 255).astype(np.uint8)
    fa = Features(np.zeros((200, 2), np.float32), da, np.ones(200, np.float32))
    fb = Features(np.zeros((200, 2), np.float32), db, np.ones(200, np.float32))
    got = match_features(fa, fb, ratio=0.8)
    assert {tuple(p) for p in got.tolist()} == _brute(da, db, 0.8)
    assert len(got) > 100          # the 140 shared descriptors match, the others mostly do not
