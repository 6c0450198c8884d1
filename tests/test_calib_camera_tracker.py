"""camera-tracker on a rendered static-scene recording with a known T_tracker_camera (small sizes; the
target figures come from `bench/eval_calib.py camera-tracker`)."""
import json
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipelines.calibration.camera_tracker import (camera_residuals, pair_residuals, pair_whiteners, refine_ax_xb,
                                                   solve_ax_xb)
from scanmap import geometry as g
from scanmap.cli import main


def test_ax_xb_solver_on_exact_and_noisy_motions():
    rng = np.random.default_rng(0)
    X = g.make_T(Rotation.from_rotvec([0.3, -1.2, 0.5]).as_matrix(), [0.04, -0.03, 0.02])
    A = np.array([g.make_T(Rotation.from_rotvec(rng.normal(0, 0.4, 3)).as_matrix(), rng.normal(0, 0.3, 3))
                  for _ in range(30)])
    B = X[None] @ A @ g.invert(X)[None]
    Xc = solve_ax_xb(A, B)
    d, a = g.pose_error(X, Xc)
    assert d < 1e-9 and a < 1e-6
    # noisy camera motions and two slipped pairs: the robust refinement stays within a millimetre
    An = A.copy()
    An[:, :3, 3] += rng.normal(0, 1e-3, (30, 3))
    An[:2, :3, 3] += 0.02
    Xr = refine_ax_xb(solve_ax_xb(An, B), An, B)
    d, a = g.pose_error(X, Xr)
    assert d < 1e-3 and math.degrees(a) < 0.1
    dist, _ = pair_residuals(Xr, An, B)
    assert dist[:2].min() > 5 * np.median(dist[2:])


def test_information_weighting_trusts_the_certain_pairs():
    # half the pairs have 10x noisier camera translations (sliding ICP); their information says so
    rng = np.random.default_rng(2)
    X = g.make_T(Rotation.from_rotvec([0.3, -1.2, 0.5]).as_matrix(), [0.04, -0.03, 0.02])
    m = 40
    A = np.array([g.make_T(Rotation.from_rotvec(rng.normal(0, 0.4, 3)).as_matrix(), rng.normal(0, 0.3, 3))
                  for _ in range(m)])
    B = X[None] @ A @ g.invert(X)[None]
    sig = np.where(np.arange(m) < m // 2, 0.3e-3, 3e-3)
    An = A.copy()
    An[:, :3, 3] += rng.normal(0, 1, (m, 3)) * sig[:, None]
    info = np.array([np.diag([1e8] * 3 + [1 / s ** 2] * 3) for s in sig])
    W = pair_whiteners(info)
    r = camera_residuals(X, An, B)
    C = np.linalg.inv(W[0].T @ W[0])
    assert np.allclose(np.einsum("mij,mj->mi", W, r)[0] @ np.einsum("mij,mj->mi", W, r)[0], r[0] @ np.linalg.inv(C) @ r[0])
    e_w = g.pose_error(X, refine_ax_xb(solve_ax_xb(An, B), An, B, W=W))[0]
    e_u = g.pose_error(X, refine_ax_xb(solve_ax_xb(An, B), An, B))[0]
    assert e_w < 0.6 * e_u and e_w < 0.5e-3
    # power 0: every pair alike
    W0 = pair_whiteners(info, power=0.0)
    assert np.allclose(W0, W0[0])


def test_degenerate_motion_keeps_the_unobserved_translation_at_the_prior():
    # turning about one axis only: the translation of X along it is unobservable; the stored X decides
    rng = np.random.default_rng(1)
    X = g.make_T(Rotation.from_rotvec([0.2, 0.1, -0.3]).as_matrix(), [0.03, 0.01, 0.05])
    axis_cam = X[:3, :3].T @ np.array([0, 0, 1.0])
    A = np.array([g.make_T(Rotation.from_rotvec(axis_cam * rng.uniform(-0.6, 0.6)).as_matrix(), rng.normal(0, 0.2, 3))
                  for _ in range(20)])
    B = X[None] @ A @ g.invert(X)[None]
    X_prior = X.copy()
    X_prior[:3, 3] += [0.002, -0.001, 0.004]
    Xr = refine_ax_xb(X_prior, A, B, X_prior=X_prior)
    assert abs(Xr[2, 3] - X_prior[2, 3]) < 1e-4          # along the turning axis: the prior
    assert np.linalg.norm(Xr[:2, 3] - X[:2, 3]) < 1e-4    # across it: the data


def test_camera_tracker_on_a_rendered_recording(tmp_path):
    from calib_sim import calibration_session

    X, X_stored = calibration_session(tmp_path / "s", seed=0, frames=30, hand_eye_error_mm=5.0,
                                      hand_eye_error_deg=1.0)
    (tmp_path / "c.toml").write_text("[camera_tracker]\nmax_pairs = 30\nbootstrap = 5\n")
    out = tmp_path / "T.json"
    assert main(["calibrate", "camera-tracker", str(tmp_path / "s"), "-o", str(out),
                 "--config", str(tmp_path / "c.toml")]) == 0
    res = json.loads(out.read_text())
    d, a = g.pose_error(X, np.array(res["T_tracker_camera"]))
    d0, a0 = g.pose_error(X, X_stored)
    # closer to the truth than the stored 5 mm / 1 deg; 16 pairs leave a bootstrap sigma of ~1.6 mm here
    # (measured 3.1 mm with the flying-pixel filter, 1.7 mm without: variance, not the bias the filter
    # removes; the 2 mm target is measured on 60 frames by the bench)
    assert 1e3 * d < 4.0 and math.degrees(a) < 0.2, (1e3 * d, math.degrees(a))
    assert res["uncertainty"]["translation_mm"] > 0 and res["pairs_used"] >= 10
    imp = res["improvement"]
    assert imp["estimated_mm"] < imp["stored_mm"]


def test_camera_tracker_errors(tmp_path, capsys):
    assert main(["calibrate", "camera-tracker", str(tmp_path / "nope"), "-o", str(tmp_path / "T.json")]) == 2
    assert "error:" in capsys.readouterr().err


def test_flying_pixels_bias_the_icp_motions_and_the_filter_removes_them(tmp_path):
    # noise-free range, flying pixels on: what is left of the ICP error is the mixed pixels at depth
    # edges (in the bench they biased X by 2.2 mm on seed 2 with a bootstrap sigma of 1 mm)
    from calib_sim import calibration_motion, calibration_session
    from devices.simulator.tof import ToFNoise
    from pipelines.calibration.camera_tracker import _frame_clouds, flying_pixel_test, icp_pair
    from scanmap.config import CameraTrackerConfig
    from scanmap.session import open_session

    calibration_session(tmp_path / "s", seed=2, frames=16, jitter_mm=0.0,
                        noise=ToFNoise(sigma_1m=0.0, sigma_min=0.0))
    s = open_session(tmp_path / "s")
    T_world_camera = calibration_motion(np.array([r.t for r in s.frames]))
    c = CameraTrackerConfig()
    pairs = [(i, i + 4) for i in range(0, 12, 2)]
    mean_err = []
    for flying in (None, flying_pixel_test()):
        clouds, _ = _frame_clouds(s, range(16), c.voxel, flying=flying)
        e = []
        for i, j in pairs:
            A_true = g.invert(T_world_camera[i]) @ T_world_camera[j]
            A, _, _ = icp_pair(clouds[j], clouds[i], A_true, c.max_correspondence)
            e.append(g.pose_error(A_true, A)[0])
        mean_err.append(1e3 * float(np.mean(e)))
    raw, filtered = mean_err
    assert raw > 2.0 and filtered < 0.5 * raw, mean_err
