"""Simulate a whole scan: write OUT/session/ (through scanmap.session.SessionWriter) and OUT/truth/.

The truth layout is documented in docs/truth-format.md. Frames: the truth's world frame = the map
frame = the tracking frame before any switching bias; floor at z = 0.
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from scanmap import geometry
from scanmap.config import SimulatorConfig
from scanmap.errors import ScanmapError
from scanmap.session import SessionWriter, format_pose_rows, POSES_HEADER

from devices.simulator.close_pass import ClosePassPath, plan_close_passes
from devices.simulator.path import CalibrationPath, make_path
from devices.simulator.scene import FLOOR_LABEL, Scene
from devices.simulator.scenes import make_scene
from devices.simulator.tof import ToFNoise, depth_to_raw, exposure_schedule, o3d301_camera, render_frame
from devices.simulator.tracker import TrackerFaults, jitter_for_seed, plan_faults, timing_for_seed
from devices.simulator.truth import TRUTH_FORMAT, TRUTH_VERSION, dumps_compact, write_labelled_ply
from scanmap.trajectory import write_tum

T_FIRST_FRAME = 1.0   # s after the tracker stream starts
TRACKER_TAIL = 1.0    # s of tracker stream after the last frame


@dataclass
class SimulationResult:
    out: Path
    session: Path
    truth: Path
    frames: int
    tracker_samples: int
    valid_pixel_share: float
    surface_samples: int
    seconds: float


def random_hand_eye(seed: int) -> np.ndarray:
    """A non-trivial T_tracker_camera: the tracker screwed on the camera at 30-60 mm, its axes one of
    the 24 axis-aligned orientations plus a 1-5 degree mounting error."""
    rng = np.random.default_rng([seed, 707])
    axis_aligned = Rotation.from_euler("xyz", np.deg2rad(90 * rng.integers(0, 4, 3)))
    tilt = Rotation.from_rotvec(_unit(rng) * np.deg2rad(rng.uniform(1, 5)))
    t = _unit(rng) * rng.uniform(0.03, 0.06)
    return geometry.make_T((tilt * axis_aligned).as_matrix(), t)


def _unit(rng) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def perturb_pose(T: np.ndarray, mm: float, deg: float, seed: int) -> np.ndarray:
    """T @ dT with dT a translation of `mm` and a rotation of `deg` about random axes."""
    if mm == 0 and deg == 0:
        return T.copy()
    rng = np.random.default_rng([seed, 808])
    dT = geometry.make_T(Rotation.from_rotvec(_unit(rng) * np.deg2rad(deg)).as_matrix(), _unit(rng) * mm / 1000)
    return T @ dT


def voxel_keys(points: np.ndarray, voxel: float) -> np.ndarray:
    """One int64 key per voxel of edge `voxel` (points within +-10 km). points (n,3) -> (n,)."""
    k = np.floor(points / voxel).astype(np.int64) + (1 << 20)
    return (k[:, 0] << 42) | (k[:, 1] << 21) | k[:, 2]


def voxel_unique(points: np.ndarray, labels: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """One point (the first) per voxel of edge `voxel`. points (n,3), labels (n,) -> (m,3), (m,)."""
    if len(points) == 0:
        return points.reshape(0, 3), labels.reshape(0)
    _, idx = np.unique(voxel_keys(points, voxel), return_index=True)
    return points[idx], labels[idx]


@dataclass
class Rig:
    """One simulated world: scene, camera, hand-held path, hand-eye and the tracker's fault model.

    Live use (a simulated device): ``rig = make_rig(cfg)``; ``rig.tracker.apply(t, rig.true_tracker(t))``
    gives the faulty 250 Hz stream chunk by chunk, ``rig.render(i)`` frame i (exposure ``rig.t_exposure[i]``,
    stored time ``rig.t_frames[i]``)."""
    cfg: SimulatorConfig
    scene: Scene
    camera: object
    path: object
    t_exposure: np.ndarray          # (K,) true exposure times
    t_frames: np.ndarray            # (K,) stored frame times (exposure + latency)
    t_tracker: np.ndarray           # (N,) tracker sample times
    T_tracker_camera: np.ndarray
    T_tracker_camera_stored: np.ndarray
    events: list
    jitter_mm: float
    tracker: TrackerFaults
    noise: ToFNoise
    exposure: np.ndarray | None = None   # (K,) exposure factor per frame (None: constant)
    _rc: object = None
    _rc_obstacles: object = None
    timing: dict = field(default_factory=dict)   # tracker rate_hz, stamp_jitter_s, drop_share
    reference: object = None        # devices.simulator.reference.ReferenceRig (cfg.reference), else None
    T_tracking_world: np.ndarray = field(default_factory=lambda: np.eye(4))   # cfg.resolve_seed's frame

    def true_camera(self, t: np.ndarray) -> np.ndarray:
        return self.path.poses(t)

    def true_tracker(self, t: np.ndarray) -> np.ndarray:
        """True T_world_tracker (n,4,4) at t (n,)."""
        return self.path.poses(t) @ geometry.invert(self.T_tracker_camera)

    def render(self, i: int):
        if self._rc is None:
            self._rc = self.scene.raycasting_scene()
            self._rc_obstacles = self.scene.obstacle_raycasting_scene()
        return render_frame(self._rc, self.scene, self.camera, self.path.poses(self.t_exposure[i : i + 1])[0],
                            np.random.default_rng([int(self.cfg.seed), 606, i]), self.noise, self._rc_obstacles,
                            1.0 if self.exposure is None else float(self.exposure[i]))


def make_rig(cfg: SimulatorConfig, noise: ToFNoise | None = None) -> Rig:
    """Build the world of `cfg` (validated) without writing anything."""
    if cfg.frames < 1:
        raise ScanmapError(f"--frames must be at least 1, got {cfg.frames}")
    if cfg.speed_min <= 0 or cfg.speed_max < cfg.speed_min:
        raise ScanmapError(f"speed range {cfg.speed_min}..{cfg.speed_max} m/s is invalid")
    if cfg.frame_rate <= 0 or cfg.tracker_rate <= 0:
        raise ScanmapError(f"rates must be positive (frame {cfg.frame_rate} Hz, tracker {cfg.tracker_rate} Hz)")
    if not abs(cfg.latency_ms) < 500:
        raise ScanmapError(f"latency {cfg.latency_ms} ms is out of range (|latency| < 500 ms)")
    if not (np.isfinite(cfg.hand_eye_error_mm) and np.isfinite(cfg.hand_eye_error_deg)):
        raise ScanmapError(f"hand-eye error {cfg.hand_eye_error_mm} mm / {cfg.hand_eye_error_deg} deg is not finite")
    if cfg.jitter_mm is not None and not 0 <= cfg.jitter_mm < 100:
        raise ScanmapError(f"jitter {cfg.jitter_mm} mm is out of range")
    if not 1 <= cfg.exposure_change <= 4:
        raise ScanmapError(f"exposure change {cfg.exposure_change} must be within 1..4 (max/min exposure factor)")
    if not 0 <= cfg.close_passes <= 20:
        raise ScanmapError(f"close passes {cfg.close_passes} must be within 0..20")
    seed = int(cfg.seed)
    scene = make_scene(seed, cfg.obstacles, cfg.robot, cfg.scene)
    t_exposure = T_FIRST_FRAME + np.arange(cfg.frames) / cfg.frame_rate
    t_end = float(t_exposure[-1] + TRACKER_TAIL)
    if cfg.motion == "calibration":
        standoff = min(2.2, min(scene.half_extent) - 0.5)
        if scene.family != "classic":     # clutter reaches farther out: stand where the walk's loop runs
            standoff = min(scene.obstacle_radius + 1.3, min(scene.half_extent) - 0.5)
        path = CalibrationPath(standoff=standoff, static=cfg.static)
    else:
        path = make_path(seed, scene.obstacle_radius, scene.half_extent, 0.0, t_end,
                         (cfg.speed_min, cfg.speed_max), static=cfg.static)
        if cfg.close_passes > 0 and not cfg.static:
            path = ClosePassPath(path, plan_close_passes(path, scene.raycasting_scene(), o3d301_camera(),
                                                         float(t_exposure[0]), float(t_exposure[-1]),
                                                         cfg.close_passes, np.random.default_rng([seed, 1414])))
    T_tracker_camera = random_hand_eye(seed)
    T_stored = perturb_pose(T_tracker_camera, cfg.hand_eye_error_mm, cfg.hand_eye_error_deg, seed)
    T_camera_tracker = geometry.invert(T_tracker_camera)
    timing = {"rate_hz": float(cfg.tracker_rate), "stamp_jitter_s": 0.0, "drop_share": 0.0}
    if cfg.faults == "all" and cfg.draw_timing:
        timing = timing_for_seed(seed)
    t_trk = np.arange(0.0, t_end + 1e-9, 1.0 / timing["rate_hz"])

    def tracker_position(t: float) -> np.ndarray:
        return (path.poses(np.array([t])) @ T_camera_tracker)[0, :3, 3]

    fault_seed = seed if cfg.resolve_seed is None else int(cfg.resolve_seed)
    events = plan_faults(cfg.faults, float(t_trk[0]), float(t_trk[-1]), np.random.default_rng([fault_seed, 909]),
                         tracker_position)
    jitter = jitter_for_seed(seed) if cfg.jitter_mm is None else float(cfg.jitter_mm)
    faults = TrackerFaults(events, jitter_mm=jitter, seed=fault_seed, rate_hz=timing["rate_hz"],
                           stamp_jitter_s=timing["stamp_jitter_s"], drop_share=timing["drop_share"])
    exposure = None if cfg.exposure_change == 1 else exposure_schedule(cfg.frames, cfg.exposure_change,
                                                                       np.random.default_rng([seed, 1313]))
    reference = None
    if cfg.reference:
        from devices.simulator.reference import make_reference
        reference = make_reference(seed, scene.half_extent, events, float(t_trk[0]), float(t_trk[-1]), timing,
                                   cfg.reference_moves_mm, fault_seed)
    return Rig(cfg, scene, o3d301_camera(), path, t_exposure, t_exposure + cfg.latency_ms / 1000.0, t_trk,
               T_tracker_camera, T_stored, events, jitter, faults, noise or ToFNoise(), exposure, timing=timing,
               reference=reference, T_tracking_world=resolved_frame(cfg.resolve_seed))


def resolved_frame(resolve_seed: int | None) -> np.ndarray:
    """T_tracking_world of a recording made after the base stations were re-solved (identity for None):
    turned 2-20 deg about the vertical, tilted up to 0.3 deg, moved 5-50 cm."""
    if resolve_seed is None:
        return np.eye(4)
    rng = np.random.default_rng([int(resolve_seed), 2030])
    yaw = Rotation.from_rotvec([0, 0, np.deg2rad(rng.uniform(2, 20) * rng.choice([-1, 1]))])
    tilt = Rotation.from_rotvec(np.r_[_unit(rng)[:2], 0] * np.deg2rad(rng.uniform(0, 0.3)))
    return geometry.make_T((tilt * yaw).as_matrix(), _unit(rng) * rng.uniform(0.05, 0.5))


def simulate(out: str | Path, cfg: SimulatorConfig, noise: ToFNoise | None = None,
             progress=None) -> SimulationResult:
    """Simulate a scan into `out` (must not hold a session yet). progress(i, n) is called per frame."""
    t_wall = time.monotonic()
    out = Path(out)
    session_dir, truth_dir = out / "session", out / "truth"
    if (session_dir / "frames.csv").exists() or (truth_dir / "truth.json").exists():
        raise ScanmapError(f"{out} already holds a simulated scan; choose another output folder")
    rig = make_rig(cfg, noise)
    truth_dir.mkdir(parents=True, exist_ok=True)
    seed, scene, camera, faults = int(cfg.seed), rig.scene, rig.camera, rig.tracker
    t_frames, t_trk = rig.t_frames, rig.t_tracker
    T_world_camera = rig.true_camera(rig.t_exposure)
    T_world_tracker_true = rig.true_tracker(t_trk)
    T_tracker_camera, T_tracker_camera_stored = rig.T_tracker_camera, rig.T_tracker_camera_stored
    events, jitter, noise = rig.events, rig.jitter_mm, rig.noise

    devices = {
        "camera": {"kind": "simulated", "model": "ifm O3D301 (simulated)", "frame_rate_hz": cfg.frame_rate},
        "tracker": {"kind": "simulated", "model": "Lighthouse tracker (simulated)", "rate_hz": rig.timing["rate_hz"]},
    }
    extra = {"simulated": {"seed": seed, "faults": cfg.faults, "truth": "../truth"}}
    surf_p: list[np.ndarray] = []
    surf_l: list[np.ndarray] = []
    valid_share = []
    flying_total = 0
    written_to = 0
    with SessionWriter(session_dir, camera, T_tracker_camera_stored, tracking_frame="lighthouse",
                       devices=devices, extra=extra, png_compression=cfg.png_compression) as writer:
        for i in range(cfg.frames):
            # stream the tracker up to a little past this frame, as a live recording would
            upto = int(np.searchsorted(t_trk, t_frames[i] + 0.2))
            if upto > written_to:
                _add_poses(writer, faults, t_trk[written_to:upto], T_world_tracker_true[written_to:upto],
                           rig.T_tracking_world)
                written_to = upto
            fr = rig.render(i)
            writer.add_frame(float(t_frames[i]), depth_to_raw(fr.depth_m, camera), fr.amplitude, fr.confidence)
            valid_share.append(float(fr.valid.mean()))
            flying_total += int(fr.flying.sum())
            p, lab = voxel_unique(fr.hit_world[fr.valid].astype(np.float64), fr.label[fr.valid], cfg.surface_voxel)
            surf_p.append(p)
            surf_l.append(lab)
            if len(surf_p) >= 20:          # bound memory on long recordings
                merged = voxel_unique(np.vstack(surf_p), np.concatenate(surf_l), cfg.surface_voxel)
                surf_p, surf_l = [merged[0]], [merged[1]]
            if progress:
                progress(i + 1, cfg.frames)
        if written_to < len(t_trk):
            _add_poses(writer, faults, t_trk[written_to:], T_world_tracker_true[written_to:], rig.T_tracking_world)
        if rig.reference is not None:
            from devices.simulator.reference import write_reference
            write_reference(writer, rig.reference, t_trk, rig.T_tracking_world)

    pts, labs = voxel_unique(np.vstack(surf_p), np.concatenate(surf_l), cfg.surface_voxel)
    _write_truth(truth_dir, cfg, scene, t_frames, T_world_camera, t_trk, T_world_tracker_true, events, jitter,
                 T_tracker_camera, T_tracker_camera_stored, pts, labs, camera, noise,
                 float(np.mean(valid_share)), flying_total, rig.timing, rig.reference)
    return SimulationResult(out, session_dir, truth_dir, cfg.frames, len(t_trk), float(np.mean(valid_share)),
                            len(pts), time.monotonic() - t_wall)


def _add_poses(writer, faults: TrackerFaults, t: np.ndarray, T_world_tracker: np.ndarray,
               T_tracking_world: np.ndarray | None = None) -> None:
    """The faulty stream of true times t as the host sees it: stamps jittered, some samples dropped."""
    T_out, v_out = faults.apply(t, T_world_tracker)
    if T_tracking_world is not None:
        T_out = T_tracking_world @ T_out
    ts, keep = faults.stamps(t)
    writer.add_poses(ts[keep], T_out[keep], v_out[keep])


def obstacle_planning_scene(scene: Scene):
    """The true obstacles as a scanmap.obstacles.ObstacleScene (one primitive per part; floor as a plane)."""
    from scanmap.obstacles import Box, Cylinder, ObstacleScene, Plane
    boxes, cyls = [], []
    for ob in scene.obstacles:
        for k, part in enumerate(ob.parts):
            name = ob.name if len(ob.parts) == 1 else f"{ob.name}_part{k}"
            if part.kind == "box":
                boxes.append(Box(name, part.T_world_part, part.size))
            else:
                cyls.append(Cylinder(name, part.T_world_part, part.radius, part.length))
    return ObstacleScene(boxes=boxes, planes=[Plane("floor", [0, 0, 1], 0.0)], cylinders=cyls, frame="world")


def _write_truth(truth: Path, cfg, scene: Scene, t_frames, T_world_camera, t_trk, T_world_tracker, events,
                 jitter_mm, T_tracker_camera, T_tracker_camera_stored, pts, labs, camera, noise, valid_share,
                 flying_total, timing: dict | None = None, reference=None) -> None:
    import open3d as o3d

    write_tum(truth / "camera_poses.txt", t_frames, T_world_camera,
              "true camera poses T_world_camera at the session's frame timestamps: t tx ty tz qx qy qz qw")
    (truth / "tracker_poses.csv").write_text(POSES_HEADER + "\n" + format_pose_rows(
        t_trk, T_world_tracker, np.ones(len(t_trk), bool)))
    o3d.io.write_triangle_mesh(str(truth / "scene.ply"), scene.legacy_mesh(), write_ascii=False)
    obstacles = {
        "format": "scanmap-truth-obstacles", "version": 1, "frame": "world", "units": "m",
        "floor": {"name": "floor", "label": FLOOR_LABEL, "normal": [0.0, 0.0, 1.0], "offset": 0.0},
        "obstacles": [o.to_dict() for o in scene.obstacles],
        "planning_scene": obstacle_planning_scene(scene).to_dict(),
    }
    (truth / "obstacles.json").write_text(dumps_compact(obstacles))
    (truth / "faults.json").write_text(dumps_compact({
        "mode": cfg.faults, "jitter_mm": jitter_mm, "timing": timing,
        "events": [e.to_dict() for e in events]}))
    write_labelled_ply(truth / "surface_samples.ply", pts, labs)
    meta = {
        "format": TRUTH_FORMAT, "version": TRUTH_VERSION, "seed": int(cfg.seed),
        "settings": asdict(cfg), "session": "../session",
        "world_frame": "map = truth world = tracking frame before any switching bias; floor z = 0",
        "T_tracker_camera": T_tracker_camera.tolist(),
        "T_tracking_world": resolved_frame(cfg.resolve_seed).tolist(),
        "T_tracker_camera_stored": T_tracker_camera_stored.tolist(),
        "camera": camera.to_dict(), "tof_noise": asdict(noise),
        "labels": {str(k): v for k, v in scene.label_names.items()},
        "cell": {"half_extent_m": list(scene.half_extent), "obstacle_radius_m": scene.obstacle_radius,
                 "scene": scene.family},
        "stats": {"frames": int(len(t_frames)), "tracker_samples": int(len(t_trk)),
                  "valid_pixel_share": valid_share, "flying_pixels": int(flying_total),
                  "surface_samples": int(len(pts))},
        "files": {"camera_poses": "camera_poses.txt", "tracker_poses": "tracker_poses.csv", "mesh": "scene.ply",
                  "obstacles": "obstacles.json", "faults": "faults.json", "surface_samples": "surface_samples.ply"},
    }
    if scene.fence is not None:
        meta["cell"]["fence"] = scene.fence.tolist()
    if scene.robot is not None:
        # the arm as `scanmap reconstruct --robot --joints --calibration` takes it
        (truth / "robot_calibration.json").write_text(dumps_compact(
            {"T_base_vr": np.linalg.inv(scene.robot.T_world_base).tolist(), "source": "simulator truth"}))
        (truth / "robot_joints.csv").write_text(scene.robot.joints_csv())
        meta["robot"] = {"urdf": scene.robot.urdf, "label": scene.robot_label, "joints": scene.robot.joints,
                         "T_world_base": scene.robot.T_world_base.tolist()}
        meta["files"].update({"robot_calibration": "robot_calibration.json", "robot_joints": "robot_joints.csv"})
    if reference is not None:
        from devices.simulator.reference import write_reference_truth
        meta["files"].update(write_reference_truth(truth, reference, t_trk))
    (truth / "truth.json").write_text(dumps_compact(meta))
