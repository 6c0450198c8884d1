"""Stitching real camera images: the TUM fr1_rpy slice (../shared/data/tum_fr1_rpy), its grey images
imported as amplitude, its motion-capture trajectory as the tracker."""
import json

import numpy as np
import pytest

from scanmap.config import StitchConfig
from scanmap.session import open_session


@pytest.fixture(scope="module")
def tum(shared_data):
    return open_session(shared_data / "tum_fr1_rpy")


def test_tum_grey_images_are_the_amplitude(tum):
    assert all(r.amplitude.startswith("gray/") for r in tum.frames)
    # each depth map takes the grey image nearest in time (the slice's are 15-17 ms later)
    t_img = np.array([float(r.amplitude[5:-4]) for r in tum.frames])
    t_depth = np.array([r.t for r in tum.frames])
    assert np.all(np.abs(t_img - t_depth) < 0.02) and np.all(np.diff(t_img) > 0)
    f = tum.load_frame(tum.frames[3])
    assert f.amplitude.shape == f.depth_m.shape == (480, 640) and f.amplitude.max() > 100


def test_tum_rgb_turned_grey(shared_data, tmp_path):
    import cv2
    src = shared_data / "tum_fr1_rpy"
    dst = tmp_path / "tum"
    (dst / "rgb").mkdir(parents=True)
    (dst / "depth").symlink_to(src / "depth")
    for name in ("depth.txt", "groundtruth.txt", "camera.json"):
        (dst / name).symlink_to(src / name)
    lines = ["# colour images", "# timestamp filename"]
    for row in (src / "gray.txt").read_text().splitlines()[2:5]:
        t, rel = row.split()
        g = cv2.imread(str(src / rel), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(dst / "rgb" / f"{t}.png"), cv2.merge([g, g, g]))
        lines.append(f"{t} rgb/{t}.png")
    (dst / "rgb.txt").write_text("\n".join(lines) + "\n")
    s = open_session(dst)
    with_amp = [r for r in s.frames if r.amplitude]
    assert len(with_amp) == 3
    f = s.load_frame(with_amp[0])
    assert f.amplitude.ndim == 2 and np.array_equal(f.amplitude, s.load_frame(with_amp[0]).amplitude)
    g0 = cv2.imread(str(src / open_session(src).frames[0].amplitude), cv2.IMREAD_UNCHANGED)
    assert np.abs(f.amplitude.astype(int) - g0).max() <= 1


def test_tum_slice_stitches_and_decomposes_against_the_mocap(tum, tmp_path):
    from pipelines.stitching.evaluate import frames_in_pairs_share
    from pipelines.stitching.run import run_stitching, write_outputs
    sub = tum.subset(tum.frames[20:30])           # ~0.7 s of turning at up to 60 deg/s
    res = run_stitching(sub, StitchConfig(max_group_size=5, n_features=1000))
    d = json.loads(write_outputs(res, tmp_path).read_text())
    assert {k for g in d["groups"] for k in g["frames"]} <= {r.index for r in sub.frames}
    assert frames_in_pairs_share(sub, d) >= 0.8
    # against the mocap: the whole slice gives a median of ~0.8 deg (bench figure in the note);
    # this is its fastest stretch (rolling shutter and blur of a turning Kinect), ~1.4 deg
    rot = [p["consistency"]["rotation_deg"] for p in d["pairs"] if "consistency" in p]
    assert len(rot) >= 8 and np.median(rot) <= 2.0
    assert list((tmp_path / "panoramas").glob("*.png"))


def test_tum_15_hz_frames_are_stitched_at_5_hz(tum, tmp_path):
    """stitch.max_rate_hz = 5: of the 15 Hz slice every third frame is stitched, and the
    coverage figures count the frames the stage was to use."""
    from pipelines.stitching.evaluate import frames_in_pairs_share
    from pipelines.stitching.run import run_stitching, stitch_step, write_outputs
    t = np.array([r.t for r in tum.frames])
    five = StitchConfig(max_rate_hz=5.0)
    assert stitch_step(t, five) == 3 and stitch_step(t, StitchConfig(frame_step=2)) == 2
    assert stitch_step(t[::3], five) == 1                  # 5 Hz: every frame
    sub = tum.subset(tum.frames[20:38])
    res = run_stitching(sub, StitchConfig(max_group_size=5, n_features=1000, max_rate_hz=5.0))
    d = json.loads(write_outputs(res, tmp_path).read_text())
    assert res.frame_step == d["frame_step_used"] == 3
    assert {k for g in d["groups"] for k in g["frames"]} <= {r.index for r in sub.frames[::3]}
    assert frames_in_pairs_share(sub, d) >= 0.8
