"""Real check: three O3D303 amplitude frames of a static scene pair with near-identity homographies."""
import numpy as np
import pytest

from pipelines.stitching.amplitude import amplitude_range, amplitude_to_u8
from pipelines.stitching.features import detect_features, match_features
from pipelines.stitching.homography import apply_homography, estimate_homography


@pytest.fixture(scope="module")
def ifm_frames(shared_data):
    h5py = pytest.importorskip("h5py")
    path = shared_data / "ifm" / "o3d303_3frames.h5"
    if not path.exists():
        pytest.skip(f"{path} missing")
    with h5py.File(path, "r") as f:
        g = f["o3d3xx/camera"]
        return [(g["amplitude"][f"{i:09d}"][()], g["confidence"][f"{i:09d}"][()]) for i in range(3)]


def test_static_views_pair_with_near_identity(ifm_frames):
    valid = [(c & 1) == 0 for _, c in ifm_frames]
    vr = amplitude_range([a for a, _ in ifm_frames], valid)
    feats = []
    for (a, _), v in zip(ifm_frames, valid):
        img, m = amplitude_to_u8(a, v, value_range=vr)
        assert img.dtype == np.uint8 and not img[~m].any()
        feats.append(detect_features(img, m))
    h, w = ifm_frames[0][0].shape
    corners = np.array([[0, 0], [w, 0], [w, h], [0, h]], float)
    for i, j in [(0, 1), (0, 2), (1, 2)]:
        mm = match_features(feats[i], feats[j])
        res = estimate_homography(feats[i].xy[mm[:, 0]], feats[j].xy[mm[:, 1]], w, h)
        assert res.ok, res.reason
        assert res.n_inliers >= 50 and res.n_inliers >= 0.8 * len(mm)
        # near identity: corners move by well under a pixel, inliers reproject to ~0.1 px
        assert np.abs(apply_homography(res.H, corners) - corners).max() < 1.0
        assert np.median(res.reproj_px) < 0.3
