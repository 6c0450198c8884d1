"""SIFT keypoints on masked 8-bit images and k=2 nearest-neighbour matching with Lowe's ratio test."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Features:
    """Keypoints of one image: xy (n,2) float32 pixel coordinates, desc (n,128) uint8 (SIFT's
    descriptor entries are bytes; a quarter of float32's memory when many frames are cached), size (n,)."""
    xy: np.ndarray
    desc: np.ndarray
    size: np.ndarray
    _index: object = field(default=None, repr=False, compare=False)

    def __len__(self) -> int:
        return int(self.xy.shape[0])


def _sift(n_features: int, contrast_threshold: float):
    import cv2
    return cv2.SIFT_create(nfeatures=int(n_features), contrastThreshold=float(contrast_threshold))


def detect_features(img: np.ndarray, mask: np.ndarray | None = None, *, n_features: int = 2000,
                    contrast_threshold: float = 0.02, mask_erode_px: int = 3, scale: float = 1.0) -> Features:
    """SIFT on a (H,W) uint8 image, keeping keypoints away from invalid pixels.

    The mask is eroded because the border between valid and invalid (zeroed) pixels is an
    artificial edge whose keypoints would match other images' invalid regions.
    ToF amplitude images are small and low-contrast, so the contrast threshold is lower than
    SIFT's default 0.04.
    scale < 1: SIFT runs on the image resized by this (area averaging; OpenCV's SIFT doubles its input
    first, so its cost goes with the pixels: 0.75 is ~0.55 of the time); the keypoints are returned in
    the full image's pixel coordinates and sizes.
    """
    import cv2
    if img.dtype != np.uint8 or img.ndim != 2:
        from scanmap.errors import ScanmapError
        raise ScanmapError(f"SIFT needs a 2-D uint8 image, got {img.dtype} {img.shape}")
    m = None
    if mask is not None:
        m = np.asarray(mask, np.uint8) * 255
        if mask_erode_px > 0:
            k = 2 * int(mask_erode_px) + 1
            m = cv2.erode(m, np.ones((k, k), np.uint8), borderValue=0)
    full_wh = np.array([img.shape[1], img.shape[0]], np.float32)
    if scale != 1.0:
        size_s = (max(1, round(img.shape[1] * scale)), max(1, round(img.shape[0] * scale)))
        img = cv2.resize(img, size_s, interpolation=cv2.INTER_AREA)
        m = None if m is None else cv2.resize(m, size_s, interpolation=cv2.INTER_NEAREST)
    kps, desc = _sift(n_features, contrast_threshold).detectAndCompute(img, m)
    if desc is None or not kps:
        return Features(np.zeros((0, 2), np.float32), np.zeros((0, 128), np.uint8), np.zeros(0, np.float32))
    xy = np.array([k.pt for k in kps], np.float32)
    size = np.array([k.size for k in kps], np.float32)
    if scale != 1.0:
        xy, size = _to_full_pixels(xy, size, full_wh, np.array([img.shape[1], img.shape[0]], np.float32))
    return Features(xy, np.clip(np.round(desc), 0, 255).astype(np.uint8), size)


def _to_full_pixels(xy: np.ndarray, size: np.ndarray, full_wh: np.ndarray, small_wh: np.ndarray):
    """Keypoints (n,2) and sizes (n,) found on the resized image, in the full image's pixels, with the
    offset full-size SIFT gives them. OpenCV's SIFT doubles its input and halves the coordinates found
    there, so it reports a point a quarter pixel right of and below where pixel centres put it
    (measured on TUM frames at scale 0.5: +0.25 px in x and y against full-size SIFT): x_full + 0.25 =
    (x_small + 0.25) * full / small. The factor is each axis's own (the rounded sizes of the resize):
    the nominal scale is off by up to a pixel's rounding, 0.7 px at the far edge of a 640-wide image."""
    f = full_wh / small_wh
    q = np.float32(0.25)
    return (xy + q) * f - q, size * np.float32(f.mean())


def _knn(index_owner: Features, query: np.ndarray, k: int, use_flann: bool) -> tuple[np.ndarray, np.ndarray]:
    """k nearest descriptors of index_owner for each query row: (indices (q,k), L2 distances (q,k))."""
    import cv2
    if use_flann:
        if index_owner._index is None:
            # one kd-tree forest per image, built once and reused for all its pairs
            index_owner._index = cv2.flann_Index(index_owner.desc.astype(np.float32), {"algorithm": 1, "trees": 4})
        idx, d2 = index_owner._index.knnSearch(query, k, params={"checks": 64})
        return idx.astype(int), np.sqrt(np.maximum(d2, 0))
    bf = cv2.BFMatcher(cv2.NORM_L2)
    res = bf.knnMatch(query, index_owner.desc.astype(np.float32), k=k)
    idx = np.full((len(query), k), -1, int)
    dist = np.full((len(query), k), np.inf)
    for r, ms in enumerate(res):
        for c, m in enumerate(ms[:k]):
            idx[r, c], dist[r, c] = m.trainIdx, m.distance
    return idx, dist


def _match_dense(a: Features, b: Features, ratio: float, mutual: bool) -> np.ndarray:
    """Exact matching through one (na, nb) distance matrix (a BLAS product): both directions'
    nearest neighbours come from the same matrix, so the mutual check costs nothing extra."""
    import cv2
    da = a.desc.astype(np.float32)
    db = b.desc.astype(np.float32)
    # |a|^2 + |b|^2 - 2 a.b as one product of descriptors with two extra columns, [a, |a|^2, 1] .
    # [-2 b, 1, |b|^2]: no (na, nb) passes for the norms. Byte descriptors make every term and partial
    # sum an integer below 2^24, exact in float32 in any order: the same matrix as the three-pass sum.
    # cv2.gemm, not numpy's matmul: on a shared machine multithreaded BLAS spends ~10x the CPU here
    ones_a, ones_b = np.ones((len(da), 1), np.float32), np.ones((len(db), 1), np.float32)
    d2 = cv2.gemm(np.hstack([da, (da * da).sum(1, keepdims=True), ones_a]),
                  np.hstack([-2.0 * db, ones_b, (db * db).sum(1, keepdims=True)]), 1.0, None, 0.0,
                  flags=cv2.GEMM_2_T)
    np.maximum(d2, 0, out=d2)
    # the two nearest by two passes over the matrix (argmin, then the minimum with the first masked):
    # half the time of an argpartition; equal distances fail the ratio test either way
    rows = np.arange(len(d2))
    nn = d2.argmin(axis=1)
    d_1 = d2[rows, nn]
    # b's nearest in a, before the masking; OpenCV's column argmin (first index of a tie, as numpy's)
    # reads the matrix in rows, numpy's axis-0 argmin strides down the columns at 4x the time
    back = cv2.reduceArgMin(d2, 0).ravel() if mutual else None
    d2[rows, nn] = np.inf
    d_2 = d2.min(axis=1)
    ok = np.sqrt(d_1) < ratio * np.sqrt(d_2)
    ia = np.flatnonzero(ok)
    ib = nn[ok]
    if mutual:
        keep = back[ib] == ia
        ia, ib = ia[keep], ib[keep]
    pairs = np.stack([ia, ib], axis=1)
    _, first = np.unique(pairs[:, 1], return_index=True)
    return pairs[np.sort(first)]


def match_features(a: Features, b: Features, *, ratio: float = 0.8, mutual: bool = True,
                   flann_min: int = 3000, dense_max: int = 9_000_000) -> np.ndarray:
    """Match descriptors of a to b. Returns (m,2) int indices [ia, ib].

    k=2 nearest L2 neighbours, Lowe's ratio test; with mutual=True a match must also be b's
    nearest neighbour in a (cuts the many-to-one matches repetitive texture produces). Up to
    dense_max descriptor pairs the search is exact through one distance matrix; beyond, brute force
    or (from flann_min descriptors) a FLANN kd-tree index per image, cached on the Features.
    """
    if len(a) < 2 or len(b) < 2:
        return np.zeros((0, 2), int)
    if len(a) * len(b) <= dense_max:
        return _match_dense(a, b, ratio, mutual)
    use_flann = min(len(a), len(b)) >= flann_min
    da = a.desc.astype(np.float32)
    idx, dist = _knn(b, da, 2, use_flann)
    ok = (idx[:, 0] >= 0) & (idx[:, 1] >= 0) & (dist[:, 0] < ratio * dist[:, 1])
    pairs = np.stack([np.flatnonzero(ok), idx[ok, 0]], axis=1)
    if len(pairs) == 0:
        return np.zeros((0, 2), int)
    if mutual:
        back, _ = _knn(a, b.desc[pairs[:, 1]].astype(np.float32), 1, use_flann)
        pairs = pairs[back[:, 0] == pairs[:, 0]]
    # one match per keypoint of b (ratio test alone allows two a's on one b)
    _, first = np.unique(pairs[:, 1], return_index=True)
    return pairs[np.sort(first)]
