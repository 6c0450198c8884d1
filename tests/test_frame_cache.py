"""The frame cache keeps a recorded depth map as its uint16 integers and gives back the same float32 values."""
from pathlib import Path

import numpy as np
import pytest

from scanmap.session import open_session
from scanmap.session_base import Frame, FrameCache


SAMPLE = Path(__file__).resolve().parents[1] / "data_samples" / "sample"


def test_cached_frames_equal_decoded_ones_in_fewer_bytes():
    s = open_session(SAMPLE).cache_frames(2 ** 30)
    recs = s.frames[:3]
    decoded = [s._decode(r) for r in recs]
    for r in recs:
        s.load_frame(r)
    for r, d in zip(recs, decoded):
        f = s.load_frame(r)             # from the cache
        assert f.depth_m.dtype == np.float32 and np.array_equal(f.depth_m, d.depth_m)
        assert np.array_equal(f.valid, d.valid) and np.array_equal(f.amplitude, d.amplitude)
        with pytest.raises(ValueError):
            f.depth_m[0, 0] = 1.0       # shared by every pass: read-only
    per_frame = sum(a.nbytes for a in (decoded[0].depth_m, decoded[0].amplitude, decoded[0].confidence)
                    if a is not None)
    assert s.frame_cache.bytes == 3 * (per_frame - decoded[0].depth_m.nbytes // 2)
    assert s.frame_cache.hits == 3 and s.frame_cache.misses == 3


def test_depth_that_is_not_recorded_integers_is_kept_as_it_is():
    cache = FrameCache(2 ** 20)
    depth = np.full((4, 5), 1.2345678, np.float32)
    cache.put("a", Frame(0, 0.0, depth.copy()), depth_scale=0.001)
    recorded = np.full((4, 5), 1500, np.uint16).astype(np.float32) * np.float32(0.001)   # what decoding gives
    cache.put("b", Frame(1, 0.0, recorded.copy()), depth_scale=0.001)
    assert np.array_equal(cache.get("a").depth_m, depth) and cache.get("a").depth_m.dtype == np.float32
    assert np.array_equal(cache.get("b").depth_m, recorded)
    assert cache.bytes == depth.nbytes + depth.nbytes // 2
