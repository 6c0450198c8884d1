"""SIFT keypoints on masked 8-bit images and k=2 nearest-neighbour matching with Lowe's ratio test."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Features:
    """Keypoints of one image: xy (n,2) float32 pixel coordinates, desc (n,128) uint8 (SIFT's
    descriptor entries are bytes; a quarter of float32's memory when many frames are cached), size (n,)."""
    xy: np.ndarray
    desc: np.ndarray
    size: np.ndarray

    def __len__(self) -> int:
        return int(self.xy.shape[0])


def _sift(n_features: int, contrast_threshold: float):
    import cv2
    return cv2.SIFT_create(nfeatures=int(n_features), contrastThreshold=float(contrast_threshold))


def detect_features(img: np.ndarray, mask: np.ndarray | None = None, *, n_features: int = 2000,
                    contrast_threshold: float = 0.02, mask_erode_px: int = 3) -> Features:
    """SIFT on a (H,W) uint8 image, keeping keypoints away from invalid pixels.

    The mask is eroded because the border between valid and invalid (zeroed) pixels is an
    artificial edge whose keypoints would match other images' invalid regions.
    ToF amplitude images are small and low-contrast, so the contrast threshold is lower than
    SIFT's default 0.04.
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
    kps, desc = _sift(n_features, contrast_threshold).detectAndCompute(img, m)
    if desc is None or not kps:
        return Features(np.zeros((0, 2), np.float32), np.zeros((0, 128), np.uint8), np.zeros(0, np.float32))
    xy = np.array([k.pt for k in kps], np.float32)
    size = np.array([k.size for k in kps], np.float32)
    return Features(xy, np.clip(np.round(desc), 0, 255).astype(np.uint8), size)


def match_features(a: Features, b: Features, *, ratio: float = 0.75, mutual: bool = True) -> np.ndarray:
    """Match descriptors of a to b. Returns (m,2) int indices [ia, ib].

    k=2 brute-force L2 neighbours, Lowe's ratio test; with mutual=True a match must also be b's
    nearest neighbour in a (cuts the many-to-one matches repetitive texture produces).
    """
    import cv2
    if len(a) < 2 or len(b) < 2:
        return np.zeros((0, 2), int)
    bf = cv2.BFMatcher(cv2.NORM_L2)
    da, db = a.desc.astype(np.float32), b.desc.astype(np.float32)
    knn = bf.knnMatch(da, db, k=2)
    ia, ib, ok = [], [], []
    for pair in knn:
        if len(pair) < 2:
            continue
        m, n = pair
        if m.distance < ratio * n.distance:
            ia.append(m.queryIdx)
            ib.append(m.trainIdx)
    if not ia:
        return np.zeros((0, 2), int)
    pairs = np.stack([np.asarray(ia), np.asarray(ib)], axis=1)
    if mutual:
        back = bf.match(db[pairs[:, 1]], da)
        best_a = np.array([m.trainIdx for m in back])
        pairs = pairs[best_a == pairs[:, 0]]
    # one match per keypoint of b (ratio test alone allows two a's on one b)
    _, first = np.unique(pairs[:, 1], return_index=True)
    return pairs[np.sort(first)]
