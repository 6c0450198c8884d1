"""Robust homography between two images' matched keypoints, with degeneracy checks.

A homography that passes RANSAC can still be nonsense (the striped, stretched panoramas the first
version produced): nearly singular, mirrored, extreme scale or perspective, or one that folds the
image. Those are rejected here with a reason instead of being stitched.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

METHODS = {"ransac": "RANSAC", "magsac": "USAC_MAGSAC", "usac_accurate": "USAC_ACCURATE",
           "usac_default": "USAC_DEFAULT", "lmeds": "LMEDS"}


@dataclass
class HomographyResult:
    """H (3,3) maps pixels of image i to pixels of image j (None when estimation failed);
    inliers (m,) bool over the matches passed in; reason = why it was rejected ('' = accepted)."""
    H: np.ndarray | None
    inliers: np.ndarray
    n_matches: int
    reason: str = ""
    confidence: float = 0.0
    reproj_px: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def ok(self) -> bool:
        return self.H is not None and not self.reason

    @property
    def n_inliers(self) -> int:
        return int(np.count_nonzero(self.inliers))


def apply_homography(H: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Map (n,2) pixel coordinates with a (3,3) homography. Returns (n,2)."""
    p = np.asarray(xy, np.float64) @ H[:, :2].T + H[:, 2]
    w = p[:, 2:3]
    with np.errstate(divide="ignore", invalid="ignore"):
        return p[:, :2] / w


def transfer_error(H: np.ndarray, xy_i: np.ndarray, xy_j: np.ndarray) -> np.ndarray:
    """One-way transfer error |H x_i - x_j| in pixels, (n,)."""
    return np.linalg.norm(apply_homography(H, xy_i) - xy_j, axis=1)


def check_homography(H: np.ndarray, width: int, height: int, *, max_scale: float = 2.0,
                     max_perspective: float = 0.6, min_det: float = 1e-6) -> str:
    """Return '' if H is a plausible view-to-view homography for a (width x height) image, else why not.

    Checks, in the order they catch bad fits: finite and non-singular; not mirrored (det of the
    linear 2x2 part > 0); singular values of the local Jacobian at the image centre within
    [1/max_scale, max_scale]; perspective change across the image (|h31 w| + |h32 h| relative to
    h33) below max_perspective; the warped corners form a convex quadrilateral in the same order
    (a fold or a corner sent through the horizon gives a crossed or concave one).
    """
    if H is None or not np.all(np.isfinite(H)):
        return "not finite"
    if abs(H[2, 2]) < 1e-12:
        return "h33 is zero"
    H = H / H[2, 2]
    if abs(np.linalg.det(H)) < min_det:
        return "singular"
    if np.linalg.det(H[:2, :2]) <= 0:
        return "mirrored"
    persp = abs(H[2, 0]) * width + abs(H[2, 1]) * height
    if persp > max_perspective:
        return f"perspective {persp:.2f} > {max_perspective}"
    cx, cy = width / 2.0, height / 2.0
    w = H[2, 0] * cx + H[2, 1] * cy + 1.0
    if w <= 0:
        return "centre maps behind the camera"
    # Jacobian of the projective map at the image centre
    u = (H[0, 0] * cx + H[0, 1] * cy + H[0, 2]) / w
    v = (H[1, 0] * cx + H[1, 1] * cy + H[1, 2]) / w
    J = np.array([[H[0, 0] - u * H[2, 0], H[0, 1] - u * H[2, 1]],
                  [H[1, 0] - v * H[2, 0], H[1, 1] - v * H[2, 1]]]) / w
    s = np.linalg.svd(J, compute_uv=False)
    if s[0] > max_scale or s[1] < 1.0 / max_scale:
        return f"scale {s[1]:.2f}..{s[0]:.2f} outside 1/{max_scale}..{max_scale}"
    corners = np.array([[0, 0], [width, 0], [width, height], [0, height]], np.float64)
    pw = np.hstack([corners, np.ones((4, 1))]) @ H.T
    if np.any(pw[:, 2] <= 0):
        return "a corner maps behind the camera"
    q = pw[:, :2] / pw[:, 2:3]
    e = np.roll(q, -1, axis=0) - q
    cross = e[:, 0] * np.roll(e, -1, axis=0)[:, 1] - e[:, 1] * np.roll(e, -1, axis=0)[:, 0]
    if not (np.all(cross > 0) or np.all(cross < 0)):
        return "warped corners out of order"
    return ""


def inlier_spread(xy: np.ndarray, width: int, height: int) -> float:
    """Area of the convex hull of (n,2) points relative to the image area."""
    import cv2
    if len(xy) < 3:
        return 0.0
    hull = cv2.convexHull(np.asarray(xy, np.float32))
    return float(cv2.contourArea(hull)) / float(width * height)


def estimate_homography(xy_i: np.ndarray, xy_j: np.ndarray, width: int, height: int, *,
                        method: str = "magsac", threshold_px: float = 2.0, confidence: float = 0.999,
                        max_iters: int = 5000, min_inliers: int = 15, min_inlier_ratio: float = 0.25,
                        min_spread: float = 0.03, max_scale: float = 2.0,
                        max_perspective: float = 0.6, seed: int | None = 0) -> HomographyResult:
    """Robust homography from matched (m,2) pixel coordinates (i -> j), then the degeneracy checks.

    confidence of the result follows Brown & Lowe's probabilistic match verification:
    n_inliers / (8 + 0.3 n_matches), >= 1 for a pair that is very likely a true match.
    """
    import cv2
    m = len(xy_i)
    empty = np.zeros(m, bool)
    if m < max(4, min_inliers):
        return HomographyResult(None, empty, m, f"{m} matches < {max(4, min_inliers)}")
    if method not in METHODS:
        from scanmap.errors import ScanmapError
        raise ScanmapError(f"unknown homography method {method!r} (one of {', '.join(METHODS)})")
    if seed is not None:
        cv2.setRNGSeed(int(seed))
    H, mask = cv2.findHomography(np.asarray(xy_i, np.float32), np.asarray(xy_j, np.float32),
                                 getattr(cv2, METHODS[method]), float(threshold_px),
                                 maxIters=int(max_iters), confidence=float(confidence))
    if H is None or mask is None:
        return HomographyResult(None, empty, m, "no homography found")
    H = H / H[2, 2]
    err = transfer_error(H, xy_i, xy_j)
    # MAGSAC's mask is soft-thresholded; one hard threshold keeps inlier counts comparable
    inl = (mask.ravel() > 0) & (err <= threshold_px * 1.5)
    res = HomographyResult(H, inl, m, "", confidence=float(inl.sum()) / (8.0 + 0.3 * m),
                           reproj_px=err[inl])
    n = int(inl.sum())
    if n < min_inliers:
        res.reason = f"{n} inliers < {min_inliers}"
    elif n < min_inlier_ratio * m:
        res.reason = f"inlier ratio {n / m:.2f} < {min_inlier_ratio}"
    elif inlier_spread(xy_i[inl], width, height) < min_spread:
        res.reason = "inliers cover too small an area"
    else:
        res.reason = check_homography(H, width, height, max_scale=max_scale, max_perspective=max_perspective)
    return res
