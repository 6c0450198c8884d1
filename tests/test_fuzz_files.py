"""Fuzz tests (issue 19) of the file parsers: session folders (session.json, frames.csv, poses.csv, PNG
frames), config TOML, the hand-eye samples CSV, tracker-check's poses.csv and the probed points CSV of
`scanmap probe build`. See fuzz_harness."""
from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from bad_input import write_session
from fuzz_harness import address_space_cap, fuzz_settings, mutated, run_case

_WORK = Path(tempfile.mkdtemp(prefix="scanmap-fuzz-"))
_SESSION = write_session(_WORK / "seed", n_frames=3, n_poses=60)
_SESSION_FILES = ["session.json", "frames.csv", "poses.csv", "depth/000001.png", "confidence/000002.png"]


@pytest.fixture(autouse=True, scope="module")
def _cap():
    with address_space_cap():
        yield
    shutil.rmtree(_WORK, ignore_errors=True)


def _session_case(which: str, data: bytes):
    from scanmap.session import open_session

    d = _WORK / "case"
    shutil.rmtree(d, ignore_errors=True)
    shutil.copytree(_SESSION, d)
    (d / which).write_bytes(data)
    s = open_session(d)
    list(s.iter_frames())
    s.camera_poses_prior()


@fuzz_settings(ci_examples=25)
@given(st.data())
def test_fuzz_session_files(data):
    which = data.draw(st.sampled_from(_SESSION_FILES))
    seed = (_SESSION / which).read_bytes()
    run_case("session files", _session_case, which, data.draw(mutated([seed], max_ops=10)))


_TOML_SEEDS = [b"[fusion]\nvoxel_size = 0.02\nmin_frames = 2\n[registration]\nvoxels = [0.04, 0.02]\n"
               b"[simulator]\nfaults = 'none'\nobstacles = 5\n[stations]\ncenter = [0.1, 0.2, 0.3]\n",
               b"[clouds]\nsmooth_radius = 3\nflying_pixel_filter = false\n[obstacles]\ngrid = 0.03\n"
               b"[reconstruct]\nexports = ['sdf', 'json']\n[tracker_check]\njump_mm = 2.5\n"]


def _config_case(data: bytes):
    from scanmap.config import load_config

    p = _WORK / "c.toml"
    p.write_bytes(data)
    load_config(p)


@fuzz_settings(ci_examples=80)
@given(mutated(_TOML_SEEDS))
def test_fuzz_config_toml(data):
    run_case("config toml", _config_case, data)


def _handeye_seed() -> bytes:
    from calib_synth import handeye_samples
    from pipelines.calibration import handeye as he

    s, _, _ = handeye_samples(5, n_stations=6, readings=2)
    return he.format_samples_csv(s).encode()


def _handeye_case(data: bytes):
    from pipelines.calibration import handeye as he
    from scanmap.config import HandEyeConfig

    s = he.parse_samples_csv(data.decode("utf-8", "replace"), "samples.csv")
    he.calibrate(he.average_stations(s), HandEyeConfig())


@fuzz_settings(ci_examples=15)
@given(st.data())
def test_fuzz_hand_eye_csv(data):
    run_case("hand-eye csv", _handeye_case, data.draw(mutated(_HANDEYE_SEEDS, max_ops=10)))


def _tracker_seed() -> bytes:
    from scanmap import geometry
    from scanmap.session import PoseStream, format_poses_csv

    rng = np.random.default_rng(3)
    t = np.arange(300) * 0.004
    T = geometry.make_T(np.eye(3)[None].repeat(len(t), 0), rng.normal(0, 2e-4, (len(t), 3)) + [0.5, 0.2, 1.0])
    return format_poses_csv(PoseStream(t, T, np.ones(len(t), bool))).encode()


def _tracker_case(data: bytes, motion: str):
    from pipelines.tracker_check import check_poses
    from scanmap.config import TrackerCheckConfig
    from scanmap.session import read_poses_csv

    p = _WORK / "poses.csv"
    p.write_bytes(data)
    s = read_poses_csv(p)
    check_poses(s.t, s.T_tracking_tracker, s.valid, TrackerCheckConfig(), motion)


@fuzz_settings(ci_examples=20)
@given(st.data())
def test_fuzz_tracker_check_csv(data):
    motion = data.draw(st.sampled_from(["static", "linear"]))
    run_case("tracker-check csv", _tracker_case, data.draw(mutated(_TRACKER_SEEDS, max_ops=10)), motion)


_HANDEYE_SEEDS = [_handeye_seed()]
_TRACKER_SEEDS = [_tracker_seed()]


def _probe_seed() -> bytes:
    from pipelines.calibration.probe import format_points_csv

    rng = np.random.default_rng(4)
    d = rng.normal(size=(8, 3))
    ang = np.radians([0, 90, 180, 270, 45, 135, 225, 315])
    ring = np.c_[0.06 * np.cos(ang), 0.06 * np.sin(ang), np.r_[np.full(4, -0.4), np.full(4, 0.35)]]
    groups = [("table", "box", np.array([[0, 0, 0.7], [1.2, 0, 0.7], [1.2, 0.8, 0.7], [0, 0, 0]])),
              ("wall", "plane", np.array([[2, 0, 0], [2, 1, 0], [2, 0, 1]])),
              ("ball", "sphere", [0.3, 0.3, 1.0] + 0.1 * d / np.linalg.norm(d, axis=1, keepdims=True)),
              ("post", "cylinder", ring + [1.0, 0.5, 0.6])]
    return format_points_csv(groups).encode()


def _probe_case(data: bytes):
    from pipelines.calibration.probe import build_scene, parse_points_csv

    build_scene(parse_points_csv(data.decode("utf-8", "replace"), "points.csv"))


@fuzz_settings(ci_examples=20)
@given(mutated([_probe_seed()], max_ops=10))
def test_fuzz_probe_points_csv(data):
    run_case("probe points csv", _probe_case, data)


def test_harness_bounds_a_case_that_allocates_too_much(monkeypatch):
    """The harness itself: a case over the memory bound fails whichever way memory is measured (the
    growth of the peak resident set counts numpy's and C libraries' allocations, tracemalloc numpy's)."""
    import fuzz_harness

    monkeypatch.setattr(fuzz_harness, "MAX_BYTES", 50e6)
    for rss in {fuzz_harness.USE_RSS, False}:
        monkeypatch.setattr(fuzz_harness, "USE_RSS", rss)
        with pytest.raises(AssertionError, match="one case took"):
            run_case("harness self-test", lambda: np.ones(10_000_000).sum())       # 80 MB, touched
        run_case("harness self-test", lambda: np.ones(1000).sum())
    fuzz_harness.STATS.pop("harness self-test", None)
