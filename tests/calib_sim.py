"""A calibration recording rendered with the simulator's parts (devices/simulator): the camera waved
about all three axes in front of a static cell, as a camera-to-tracker calibration asks for (the
`scanmap simulate` walk turns mostly about the vertical, which leaves one direction of the translation
unobservable). Truth: T_tracker_camera; the session stores a perturbed one."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from devices.simulator.path import CalibrationPath
from devices.simulator.scan import perturb_pose, random_hand_eye
from devices.simulator.scenes import make_scene
from devices.simulator.tof import depth_to_raw, o3d301_camera, render_frame
from devices.simulator.tracker import TrackerFaults
from scanmap import geometry as g
from scanmap.session import SessionWriter


def calibration_motion(t, standoff=2.2, height=1.3):
    """T_world_camera (n,4,4) of the simulator's calibration motion (`scanmap simulate --motion calibration`)."""
    return CalibrationPath(standoff, height).poses(t)


def calibration_session(out: Path, seed=0, frames=45, frame_rate=5.0, jitter_mm=0.3, hand_eye_error_mm=5.0,
                        hand_eye_error_deg=1.0, tracker_rate=250.0, noise=None):
    """noise: a devices.simulator.tof.ToFNoise (None: the simulator's default)."""
    out = Path(out)
    scene = make_scene(seed)
    camera = o3d301_camera()
    X = random_hand_eye(seed)
    X_stored = perturb_pose(X, hand_eye_error_mm, hand_eye_error_deg, seed)
    t_f = 1.0 + np.arange(frames) / frame_rate
    t_trk = np.arange(0.0, t_f[-1] + 1.0, 1.0 / tracker_rate)
    T_trk_true = calibration_motion(t_trk) @ g.invert(X)[None]
    faults = TrackerFaults([], jitter_mm=jitter_mm, seed=seed, rate_hz=tracker_rate)
    T_trk, v = faults.apply(t_trk, T_trk_true)
    rc = scene.raycasting_scene()
    with SessionWriter(out, camera, X_stored, tracking_frame="lighthouse") as w:
        w.add_poses(t_trk, T_trk, v)
        for i, (t, T) in enumerate(zip(t_f, calibration_motion(t_f))):
            fr = render_frame(rc, scene, camera, T, np.random.default_rng([seed, 606, i]), noise)
            w.add_frame(float(t), depth_to_raw(fr.depth_m, camera), fr.amplitude, fr.confidence)
    return X, X_stored
