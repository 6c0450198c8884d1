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


def test_real_frames_through_a_session(ifm_frames, shared_data, tmp_path):
    """The three real frames written as a session of a static camera (tracker at rest): every pair
    stitched, the image motion is ~zero and nothing disagrees with the tracker."""
    import h5py
    from scanmap.camera import CameraModel
    from scanmap.config import StitchConfig
    from scanmap.session import SessionWriter, open_session
    from pipelines.stitching.run import run_stitching, write_outputs
    with h5py.File(shared_data / "ifm" / "o3d303_3frames.h5", "r") as f:
        depth = [f["o3d3xx/camera/depth"][f"{i:09d}"][()] for i in range(3)]
    h, w = depth[0].shape
    # O3D303: 176 x 132 px over 60 x 45 degrees
    fx = (w / 2) / np.tan(np.radians(30))
    cam = CameraModel(w, h, fx, fx, w / 2 - 0.5, h / 2 - 0.5, depth="radial", depth_scale=0.001)
    with SessionWriter(tmp_path / "s", cam) as sw:
        for k, ((amp, conf), d) in enumerate(zip(ifm_frames, depth)):
            sw.add_frame(0.2 * k, d.astype(np.uint16), amp.astype(np.uint16), conf.astype(np.uint8))
        for t in np.arange(-0.5, 1.0, 0.02):
            sw.add_pose(float(t), np.eye(4), True)
    res = run_stitching(open_session(tmp_path / "s"), StitchConfig())
    assert {(p.i, p.j) for p in res.pairs} == {(0, 1), (0, 2), (1, 2)}
    for p in res.pairs:
        ang = np.degrees(np.arccos(np.clip((np.trace(p.motion.R) - 1) / 2, -1, 1)))
        assert ang < 0.2 and np.linalg.norm(p.motion.t_m) < 0.005
        assert not p.flagged
    write_outputs(res, tmp_path / "out")
    assert (tmp_path / "out" / "panoramas" / "group_000.png").exists()
