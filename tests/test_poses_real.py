"""Fault repair on real depth with a real trajectory: the TUM slice with faults injected into its
groundtruth.txt (tests/tum_faults.py), scored against the untouched trajectory."""
import dataclasses
from types import SimpleNamespace

import os

import numpy as np
import pytest

from pipelines import clouds as clouds_mod
from pipelines.poses import prior_poses
from pipelines.reconstruct import downsample
from pipelines.registration import FrameCloud, register
from pipelines.texture import LazyKeypoints
from pipelines.time_offset import estimate_time_offset, resolve_time_offset
from scanmap import geometry
from scanmap.config import load_config
from scanmap.importers import load_tum
from scanmap.session import PoseStream

from tum_faults import SHARED_TUM, inject, read_groundtruth

pytestmark = pytest.mark.skipif(not (SHARED_TUM / "depth.txt").exists(), reason="shared TUM slice not present")
STEP = 3          # every 3rd frame of the slice: 43 frames at 5 Hz


def _view(session, step=STEP):
    return SimpleNamespace(poses=session.poses, frames=session.frames[::step], T_tracker_camera=session.T_tracker_camera)


def _clouds(session, view, cfg):
    out = []
    for rec in view.frames:
        fr = session.load_frame(rec)
        c = clouds_mod.frame_to_cloud(fr.depth_m, session.camera, cfg.clouds, fr.valid, fr.amplitude)
        near = np.linalg.norm(c.points, axis=1) <= cfg.registration.max_range
        p, n = downsample(c.points[near].astype(np.float64), c.normals[near].astype(np.float64),
                          cfg.registration.voxels[-1])
        out.append(FrameCloud(p, n))
    return out


@pytest.fixture(scope="module")
def faulted(tmp_path_factory):
    dst = tmp_path_factory.mktemp("tum_faulted")
    faults = inject(SHARED_TUM, dst)
    session = load_tum(dst)
    cfg = load_config(None, {})
    view = _view(session)
    clouds = _clouds(session, view, cfg)
    return SimpleNamespace(session=session, view=view, clouds=clouds, cfg=cfg, faults=faults)


def _reference(t):
    a = read_groundtruth(SHARED_TUM / "groundtruth.txt")
    ref = PoseStream(a[:, 0], geometry.T_from_pose7(a[:, 1:4], a[:, 4:8] / np.linalg.norm(a[:, 4:8], axis=1,
                                                                                            keepdims=True)),
                     np.ones(len(a), bool))
    return ref.at(t)[0]


@pytest.fixture(scope="module")
def repaired(faulted):
    f = faulted
    pri = prior_poses(f.view, f.cfg.poses)
    pri, off = resolve_time_offset(f.view, pri, f.clouds, f.cfg)
    # the TUM grey image is not one exposure with the depth: the texture vote is asked but must not decide
    keypoints = LazyKeypoints(SimpleNamespace(frames=f.view.frames, camera=f.session.camera,
                                              load_frame=f.session.load_frame, name="tum"), f.cfg.stitch)
    res = register(pri, f.clouds, dataclasses.replace(f.cfg.registration, texture=True), keypoints=keypoints)
    return pri, off, res


def _scores(f, pri, off, res):
    T_ref = _reference(pri.t + pri.time_offset_s)
    d, a = geometry.pose_error(res.T_world_camera, T_ref)
    guard = 0.05
    hit = np.zeros(len(pri.t), bool)
    for kind in ("jump", "hold", "loss"):
        for t0, t1 in f.faults[kind]:
            hit |= (pri.t + pri.time_offset_s >= t0 - guard) & (pri.t + pri.time_offset_s <= t1 + guard)
    right = ~hit & (pri.t + pri.time_offset_s < f.faults["biased_from"] - guard)
    u = res.used
    rmse_right = 1000 * np.sqrt(np.mean(d[right] ** 2))
    rmse_used = 1000 * np.sqrt(np.mean(d[u] ** 2))
    print(f"offset {1000 * off.offset_s:.1f} ms, used {u.sum()}/{len(u)}, right frames moved {rmse_right:.2f} mm, "
          f"RMSE used {rmse_used:.2f} mm, max {1000 * d[u].max():.2f} mm, statuses "
          f"{ {s: res.status.count(s) for s in set(res.status)} }")
    return rmse_right, rmse_used, 1000 * d[u].max(), u.mean()


def test_injected_faults_leave_right_frames_alone(faulted, repaired):
    rmse_right, _, max_used, share = _scores(faulted, *repaired)
    assert rmse_right <= 1.0
    assert max_used <= 15.0
    assert share >= 0.8
    # every frame not kept at its tracker pose is reported with a reason
    assert all(x["reason"] for x in repaired[2].decisions)


# a hold of 0.61 s while the camera turns, jumps of 3-53 mm and a loss (a plan drawn from the ranges)
HELD_PLAN = {
    "jumps": [(3.794, 0.086, (0.0320, -0.0181, -0.0033), 0.25), (1.586, 0.296, (-0.0005, -0.0001, -0.0031), 0.21),
              (2.118, 0.396, (0.0466, 0.0253, 0.0150), 0.34)],
    "hold": (1.208, 0.612),
    "loss": (4.282, 0.157, (-0.0059, 0.0055, 0.0006), 0.86),
}


def test_a_held_pose_the_depth_contradicts_is_not_fused(faulted, repaired, tmp_path):
    # a held position 31.6 mm off passes as "consistent" on real depth (its misfit 8.8 mm, the trusted
    # frames' own 3-9 mm), but ICP finds a pose at 3.1 mm: the depth speaks against it, so it is not verified
    f = faulted
    faults = inject(SHARED_TUM, tmp_path, HELD_PLAN)
    session = load_tum(tmp_path)
    cfg = load_config(None, {"poses": {"time_offset": repaired[1].offset_s}})
    view = _view(session)
    pri = prior_poses(view, cfg.poses, repaired[1].offset_s)
    res = register(pri, f.clouds, cfg.registration)
    t = pri.t + pri.time_offset_s
    T_ref = _reference(t)
    d_prior, _ = geometry.pose_error(pri.T_world_camera, T_ref)
    d, _ = geometry.pose_error(res.T_world_camera, T_ref)
    (h0, h1), = faults["hold"]
    held = (t >= h0) & (t <= h1 + 0.05)
    assert d_prior[held].max() > 0.025          # the plan does hold a frame far off
    assert d[held & res.used].max() <= 0.02


@pytest.mark.xfail(reason="issue 11 open: the frames the tracker had right stay put, but the depth cannot see the "
                          "14 mm / 0.5 deg switching bias: at the untouched mocap poses the frames' misfit with their "
                          "neighbours is already 3-9 mm (median 6.2; not a depth scale or offset error), ICP finds "
                          "poses more consistent than the mocap's 7-103 mm / 1-3 deg from it, and the biased poses "
                          "(misfit 8-10 mm) pass as consistent, so they stay at their tracker pose (RMSE 9.6 mm). Not the "
                          "camera model (the ROS default intrinsics fit worse); the whole biased segment aligned at "
                          "once does not find the bias either (16.1 mm after): two directions are nearly free",
                   strict=False)
def test_injected_faults_rmse_over_frames_used(faulted, repaired):
    _, rmse_used, _, _ = _scores(faulted, *repaired)
    assert rmse_used <= 5.0


def _fused(clouds, T_world_camera, use):
    from pipelines.fusion import fuse_clouds

    parts = ((c.points @ T[:3, :3].T + T[:3, 3], c.normals @ T[:3, :3].T, None)
             for c, T, u in zip(clouds, T_world_camera, use) if u)
    return fuse_clouds(parts, 0.01).points


@pytest.mark.xfail(reason="issue 11 open: the biased frames after the loss keep their 15 mm (see the RMSE xfail): "
                          "2.6 % of the map's points are more than 2 cm from the untouched map", strict=False)
def test_injected_faults_map_matches_the_untouched_one(faulted, repaired):
    # the map-level target: at most 2 % of the map's points more than 2 cm from the map fused
    # (same registration clouds, 1 cm voxels) with the untouched trajectory at the same offset
    from scipy.spatial import cKDTree

    pri, _, res = repaired
    ours = _fused(faulted.clouds, res.T_world_camera, res.used)
    ref = _fused(faulted.clouds, _reference(pri.t + pri.time_offset_s), np.ones(len(pri.t), bool))
    far = cKDTree(ref).query(ours, distance_upper_bound=0.02)[0] > 0.02
    print(f"map points > 2 cm from the untouched map: {100 * far.mean():.2f} % of {len(ours)}")
    assert far.mean() <= 0.02


@pytest.mark.skipif(not os.environ.get("SCANMAP_SLOW"), reason="slow (every frame of the slice): SCANMAP_SLOW=1")
def test_time_offset_halves_agree(faulted):
    f = faulted
    session = load_tum(SHARED_TUM)
    est = []
    for half in (slice(0, 64), slice(64, None)):
        view = SimpleNamespace(poses=session.poses, frames=session.frames[half], T_tracker_camera=np.eye(4))
        clouds = _clouds(session, view, f.cfg)
        pri = prior_poses(view, f.cfg.poses)
        o = estimate_time_offset(view, pri, clouds, f.cfg)
        print(half, o.to_dict())
        est.append(o)
    assert all(o.estimate_s is not None and o.sigma_s is not None for o in est)
    assert abs(est[0].estimate_s - est[1].estimate_s) <= 0.005
