"""Gain compensation for panoramas: one gain per frame, solved from the overlaps.

The idea of OpenCV's ``detail.GainCompensator`` (Brown & Lowe 2007): find gains g_k such that
overlapping frames agree, g_i I_i ~ g_j I_j where they overlap, in a least-squares sense with a
weak prior pulling every gain towards 1. Here it is solved on the linear amplitude before the
8-bit conversion (OpenCV works on 8-bit panorama images, which clip a 4x exposure change) and in
the log domain, where a gain is an offset and the pairwise measurement is the median log ratio of
corresponding pixels (robust to parallax, flying pixels and the odd mismatched region), each pair
weighted by its number of corresponding pixels as in OpenCV.
"""
from __future__ import annotations

from collections.abc import Mapping

import numpy as np


def overlap_log_ratio(amp_i: np.ndarray, mask_i: np.ndarray, amp_j: np.ndarray, mask_j: np.ndarray,
                      H_ij: np.ndarray, stride: int = 3) -> tuple[float, int]:
    """median(log amp_i(x) - log amp_j(H_ij x)) over the valid pixels x of i (every stride-th) that
    H_ij maps onto valid pixels of j, and their count. amp_*: (H,W) float, mask_*: (H,W) bool."""
    h, w = mask_i.shape
    vv, uu = np.mgrid[0:h:stride, 0:w:stride]
    u, v = uu.ravel(), vv.ravel()
    keep = mask_i[v, u] & (amp_i[v, u] > 0)
    u, v = u[keep], v[keep]
    q = np.stack([u, v, np.ones_like(u)], 1).astype(np.float64) @ np.asarray(H_ij, np.float64).T
    with np.errstate(divide="ignore", invalid="ignore"):
        uj = np.round(q[:, 0] / q[:, 2])
        vj = np.round(q[:, 1] / q[:, 2])
    inside = (q[:, 2] > 0) & (uj >= 0) & (uj < w) & (vj >= 0) & (vj < h)
    uj, vj = uj[inside].astype(int), vj[inside].astype(int)
    u, v = u[inside], v[inside]
    ok = mask_j[vj, uj] & (amp_j[vj, uj] > 0)
    if not ok.any():
        return 0.0, 0
    r = np.log(amp_i[v[ok], u[ok]]) - np.log(amp_j[vj[ok], uj[ok]])
    return float(np.median(r)), int(ok.sum())


def solve_gains(nodes: list, ratios: dict, prior_weight: float = 1e-3) -> dict:
    """Gains {key: g > 0} with g_a amp_a ~ g_b amp_b on every measured overlap.

    ratios: {(a, b): (median log(amp_a / amp_b), n pixels)}. Weighted least squares on log g
    (weights n / max n) plus prior_weight * (log g)^2 per frame, which fixes the common factor and
    leaves a frame without overlaps at gain 1; the result is normalised to a geometric mean of 1,
    so the panorama keeps the brightness of its average frame.
    """
    nodes = list(nodes)
    pos = {k: p for p, k in enumerate(nodes)}
    use = [(pos[a], pos[b], r, n) for (a, b), (r, n) in ratios.items() if a in pos and b in pos and n > 0
           and np.isfinite(r)]
    if not nodes:
        return {}
    nmax = max((n for *_, n in use), default=1)
    A = prior_weight * np.eye(len(nodes))
    rhs = np.zeros(len(nodes))
    for a, b, r, n in use:
        # residual x_a - x_b + r (x = log g): normal equations of weight n / nmax
        wgt = n / nmax
        A[a, a] += wgt
        A[b, b] += wgt
        A[a, b] -= wgt
        A[b, a] -= wgt
        rhs[a] -= wgt * r
        rhs[b] += wgt * r
    x = np.linalg.solve(A, rhs)
    x -= x.mean()
    return {k: float(np.exp(x[pos[k]])) for k in nodes}


def panorama_images(amplitudes: dict, masks: dict, gains: dict, *, lo_pct: float = 1.0, hi_pct: float = 99.0,
                    gamma: float = 1.0) -> Mapping:
    """Grey images (float32 0..255, what render_panorama blends) of the gain-compensated amplitudes,
    all scaled by one range: percentiles of every member's valid pixels together, so equal
    compensated amplitudes get equal grey levels across the seams. gamma <= 0: :func:`auto_gamma`.
    amplitudes: key -> (H,W) float. The result is a read-only mapping key -> (H,W) float32 that makes
    each image when it is read: a merged panorama may have hundreds of frames, and the renderer
    needs one at a time (381 images held at once took 0.46 GB at 640 x 480)."""
    from .amplitude import amplitude_range

    # the range and gamma from every third pixel (compensated after the subsampling: the same values)
    sub = {k: _compensated(amplitudes[k][::3, ::3], gains.get(k, 1.0)) for k in amplitudes}
    lo, hi = amplitude_range(list(sub.values()), [masks[k][::3, ::3] for k in sub], lo_pct, hi_pct)
    if gamma <= 0:
        gamma = auto_gamma(np.concatenate([np.clip((x - lo) / (hi - lo), 0.0, 1.0)[masks[k][::3, ::3]]
                                           for k, x in sub.items()]))
    return _GreyImages(amplitudes, masks, gains, lo, hi, gamma)


def _compensated(amp: np.ndarray, gain: float) -> np.ndarray:
    return np.asarray(amp, np.float32) * np.float32(gain)


class _GreyImages(Mapping):
    """panorama_images' result: each frame's grey image made on reading (a class: a lazy mapping)."""

    def __init__(self, amplitudes: dict, masks: dict, gains: dict, lo, hi, gamma: float):
        self._amps, self._masks, self._gains = amplitudes, masks, gains
        self._lo, self._hi, self._gamma = lo, hi, gamma

    def __getitem__(self, k) -> np.ndarray:
        x = np.clip((_compensated(self._amps[k], self._gains.get(k, 1.0)) - self._lo) / (self._hi - self._lo), 0.0, 1.0)
        if self._gamma != 1.0:
            x = x ** np.float32(self._gamma)
        return np.where(self._masks[k], x * 255.0, 0.0).astype(np.float32)

    def __iter__(self):
        return iter(self._amps)

    def __len__(self) -> int:
        return len(self._amps)


def auto_gamma(x: np.ndarray, target: float = 0.45, lo: float = 0.4, hi: float = 1.0) -> float:
    """The gamma in [lo, hi] that maps the median of x (values in [0, 1]) to `target`: a ToF
    amplitude image, dark but for the near field, is lifted; a camera image already mid-grey is not."""
    m = float(np.median(x)) if x.size else 0.5
    if not 0 < m < 1:
        return 1.0
    return float(np.clip(np.log(target) / np.log(m), lo, hi))
