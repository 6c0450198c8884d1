"""ToF amplitude (16 bit, mostly far below full scale) to an 8-bit image SIFT accepts."""
from __future__ import annotations

import numpy as np


def amplitude_range(amplitudes: list[np.ndarray], masks: list[np.ndarray],
                    lo_pct: float = 1.0, hi_pct: float = 99.0) -> tuple[float, float]:
    """Percentile range of the valid pixels of several images together.

    One range for a whole group keeps the grey levels of overlapping frames equal, so the panorama
    shows no seams where one frame's automatic scaling would differ from its neighbour's.
    amplitudes: list of (H,W) arrays; masks: list of (H,W) bool (True = valid).
    """
    vals = [np.asarray(a)[m] for a, m in zip(amplitudes, masks)]
    vals = [v[np.isfinite(v)] for v in vals if v.size]
    if not vals or sum(v.size for v in vals) == 0:
        return 0.0, 1.0
    v = np.concatenate(vals).astype(np.float64)
    lo, hi = np.percentile(v, [lo_pct, hi_pct])
    if not hi > lo:
        hi = lo + 1.0
    return float(lo), float(hi)


def amplitude_to_u8(amplitude: np.ndarray, valid: np.ndarray | None = None, *,
                    lo_pct: float = 1.0, hi_pct: float = 99.0,
                    value_range: tuple[float, float] | None = None,
                    clahe: bool = False, clahe_clip: float = 2.0, clahe_tiles: int = 8,
                    gamma: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Scale a (H,W) amplitude image to uint8 using percentiles of its valid pixels.

    valid: (H,W) bool or None (= all finite pixels). value_range overrides the percentiles (see
    :func:`amplitude_range`). Invalid pixels become 0 and are False in the returned mask.
    gamma < 1 lifts the dark far field (amplitude falls with the square of the distance).
    Returns (img (H,W) uint8, mask (H,W) bool).
    """
    a = np.asarray(amplitude, dtype=np.float64)
    mask = np.isfinite(a) if valid is None else (np.asarray(valid, bool) & np.isfinite(a))
    if value_range is None:
        value_range = amplitude_range([a], [mask], lo_pct, hi_pct)
    lo, hi = value_range
    x = np.clip((np.where(mask, a, lo) - lo) / (hi - lo), 0.0, 1.0)
    if gamma != 1.0:
        x = x ** gamma
    img = np.round(x * 255.0).astype(np.uint8)
    if clahe:
        import cv2
        tiles = max(1, int(clahe_tiles))
        img = cv2.createCLAHE(clipLimit=float(clahe_clip), tileGridSize=(tiles, tiles)).apply(img)
    img[~mask] = 0
    return img, mask


def feature_image(amplitude: np.ndarray, valid: np.ndarray, *, scaling: str = "frame", lo_pct: float = 1.0,
                  hi_pct: float = 99.0, gamma: float = 1.0, clahe: bool = False,
                  clahe_clip: float = 2.0) -> np.ndarray:
    """The (H,W) uint8 image SIFT sees, scaled by this frame's own valid pixels only.

    A session-wide range lets one bright frame (a close pass: amplitude falls with the square of
    the range; or a longer exposure) darken every other frame to a few grey levels. Scaled by its
    own percentiles, a frame looks the same whatever its exposure (a gain cancels out).
    scaling "frame": linear between the frame's lo/hi percentiles; "log": the same on log amplitude,
    which also keeps the far field of a frame that spans 100:1 (a gain is an offset there).
    """
    a = np.asarray(amplitude, np.float64)
    m = np.asarray(valid, bool) & np.isfinite(a) & (a > 0)
    if scaling == "log":
        a = np.log(np.where(m, a, 1.0))
    elif scaling != "frame":
        from scanmap.errors import ScanmapError
        raise ScanmapError(f"stitch.feature_scaling = {scaling!r} is not 'frame' or 'log'")
    img, _ = amplitude_to_u8(a, m, lo_pct=lo_pct, hi_pct=hi_pct, gamma=gamma, clahe=clahe, clahe_clip=clahe_clip)
    return img
