"""Typed configuration: one dataclass section per stage, read from a TOML file.

A TOML file holds one ``[section]`` per stage with the fields of that stage's dataclass::

    [fusion]
    voxel_size = 0.01

Unknown sections or keys are errors that name the key, so a typo never silently does nothing.
Stages receive their own section (``run_fusion(clouds, cfg.fusion)``).
"""
from __future__ import annotations

import dataclasses
import sys
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from scanmap.errors import ConfigError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


# ---- stage sections: each stage adds its dataclass here and a field in Config below ----


# ---- [stitch]: 2D stitching of amplitude images (pipelines/stitching) ----

@dataclass
class StitchConfig:
    """2D stitching: binning by pose, SIFT + robust homographies, panoramas, decomposition vs tracker."""
    # binning: "view" = position and viewing direction together (predicted overlap with the group's
    # first frame >= min_overlap); "coordinate" = the original rule (|coordinate - first frame's| <= tolerance)
    binning: typing.Literal["view", "coordinate"] = "view"
    min_overlap: float = 0.5          # view binning: predicted overlap with the group's first frame
    max_baseline_ratio: float = 0.15  # view binning: distance to the first frame / scene depth (parallax)
    bin_axis: typing.Literal["x", "y", "z", "yaw"] = "x"   # coordinate binning: which coordinate
    bin_tolerance: float = 0.1        # coordinate binning: metres (radians for yaw)
    max_group_size: int = 12
    frame_step: int = 1               # use every n-th frame
    # amplitude to 8 bit
    lo_percentile: float = 1.0
    hi_percentile: float = 99.0
    gamma: float = 1.0                # for the features
    panorama_gamma: float = 0.0       # for the panoramas; 0 = automatic: the gamma in 0.4..1 putting the median grey
                                      # mid-scale (lifts a ToF far field, leaves a camera image as it is)
    clahe: bool = False
    clahe_clip: float = 2.0
    # each frame is scaled by its own valid pixels' percentiles, so no bright frame darkens the rest:
    # "frame" linear, "log" on log amplitude (a gain is an offset; keeps the far field of a 100:1 frame)
    feature_scaling: typing.Literal["frame", "log"] = "frame"
    # features and homography
    n_features: int = 2000
    contrast_threshold: float = 0.01
    ratio: float = 0.8
    method: typing.Literal["magsac", "ransac", "usac_accurate", "usac_default", "lmeds"] = "magsac"
    threshold_px: float = 2.0
    min_inliers: int = 15
    min_inlier_ratio: float = 0.25
    max_scale: float = 2.0
    max_perspective: float = 0.6
    # panoramas
    merge_groups: bool = True
    max_canvas_factor: float = 4.0    # canvas side <= this times the image side
    blend_sharpness: float = 4.0      # feathering weight = (distance to the frame border)^this; 1 = plain feathering
    max_misalignment_px: float = 4.0  # a frame whose worst pair disagrees more with the chained homographies is left out
    gain_compensation: bool = True    # one gain per frame solved from the overlaps, so exposure changes leave no seams
    # decomposition
    use_depth_plane: bool = True      # re-fit the homography on the dominant depth plane's matches
    refine_with_depth: bool = True    # PnP refinement on all matches with valid depth
    ambiguity_deg: float = 5.0        # candidate normals closer than this: the tracker breaks the tie
    # consistency against the tracker: a pair is flagged when its rotation or translation disagreement
    # exceeds both the limit and flag_sigma times the image estimate's own 1-sigma uncertainty
    flag_rotation_deg: float = 1.0
    flag_translation_mm: float = 7.0
    flag_sigma: float = 3.5
    seed: int = 0
# -- end stitch --


# -- simulator (devices/simulator; `scanmap simulate`) --
@dataclass
class SimulatorConfig:
    """Ground-truth simulator of a tracked ToF scan (see docs/truth-format.md)."""

    seed: int = 0
    frames: int = 80
    faults: typing.Literal["none", "jumps", "all"] = "all"
    frame_rate: float = 5.0             # Hz (camera)
    tracker_rate: float = 250.0         # Hz
    speed_min: float = 0.2              # m/s, hand-held walking speed range
    speed_max: float = 0.5
    obstacles: int | None = None        # 4..8; None = random per seed
    jitter_mm: float | None = None      # tracker jitter; None = random per seed in 0.1-0.8 mm
    static: bool = False                # camera held still (tripod) for the whole recording
    motion: typing.Literal["walk", "calibration"] = "walk"  # hand-held walk round the cell, or waved about three axes
    hand_eye_error_mm: float = 0.0      # perturbs the T_tracker_camera written to session.json
    hand_eye_error_deg: float = 0.0
    latency_ms: float = 0.0             # frame timestamps = exposure time + latency (truth keeps the stored t)
    surface_voxel: float = 0.005        # m, voxel of the observed-surface samples in the truth
    png_compression: int = 1            # 0-9: zlib level of the session's PNGs (9 for bundled samples)
    exposure_change: float = 1.0        # 1..4: max/min of the camera's per-frame exposure factor (1 = constant)
    close_passes: int = 0               # times the camera leans in to 0.35-0.6 m of what it looks at


@dataclass
class BaselineConfig:
    """The tracker-only baseline (pipelines/baseline.py) that `scanmap evaluate` scores beside a result."""

    voxel_size: float = 0.01            # m, map voxel
    max_range: float = 0.0              # m, drop points farther from the camera (0 = keep all)
# -- end simulator --


# -- calibration and tracker diagnostics (pipelines/calibration, pipelines/tracker_check; issue 7) --
@dataclass
class HandEyeConfig:
    """``scanmap calibrate hand-eye``: T_base_tool_i X = Y T_vr_tracker_i."""

    sigma_mm: float = 0.3               # tracker noise per reading: residual scale of the refinement
    sigma_deg: float = 0.05
    closed_form: str = "best"           # "best" (lowest median residual of all) or shah, li, park, tsai, horaud, andreff, daniilidis
    robust: bool = True                 # soft-L1 refinement + outlier stations dropped
    robust_scale: float = 3.0           # soft-L1 knee, in units of sigma
    outlier_factor: float = 5.0         # station is an outlier above this many robust sigmas ...
    outlier_mm: float = 2.0             # ... and above this absolute residual
    outlier_deg: float = 0.3
    reading_reject_mm: float = 2.0      # readings this far from their station's median are dropped
    spread_warn_mm: float = 2.0         # note a station whose readings spread more


@dataclass
class StationsConfig:
    """``scanmap calibrate stations``: robot poses in a spherical volume element about a centre."""

    count: int = 20
    center: tuple[float, float, float] = (0.0, 0.0, 0.0)
    radius: tuple[float, float] = (0.55, 0.7)
    azimuth_deg: tuple[float, float] = (-45.0, 45.0)
    elevation_deg: tuple[float, float] = (20.0, 60.0)
    tilt_deg: float = 25.0
    roll_deg: float = 90.0
    seed: int = 0


@dataclass
class CameraTrackerConfig:
    """``scanmap calibrate camera-tracker``: T_tracker_camera from ICP camera motion vs tracker motion."""

    voxel: float = 0.03                 # m, ICP downsampling
    max_correspondence: float = 0.08    # m, ICP correspondence gate
    robust_kernel: bool = False         # Tukey kernel in the point-to-plane ICP (not better on average in the bench)
    flying_pixel_filter: bool = True    # drop mixed pixels at depth edges before ICP (they bias every pair alike; what is one: [clouds] flying_*)
    frame_step: int = 1                 # use every n-th frame
    pair_gap: int = 8                   # a frame is paired with the next this many frames
    min_rotation_deg: float = 5.0       # pairs with less relative rotation carry little information
    max_rotation_deg: float = 35.0      # wider turns overlap too little for a reliable ICP
    outlier_factor: float = 4.0         # info_weighting off: pairs with a residual above this many medians are dropped
    info_weighting: bool = True         # weight each pair by its ICP's 6x6 information matrix (Open3D's)
    info_power: float = 0.5             # ... raised to this matrix power (1: as is, 0: unweighted); 0.5 fits the
                                        # bench's true per-pair ICP errors better than 0 or 1 (t log-likelihood)
    info_floor_mm: float = 0.63         # ... plus a covariance floor per axis the ICP does not see (tracker noise)
    info_floor_deg: float = 0.032
    chi2_reject_p: float = 1e-3         # info_weighting: pairs whose whitened residual has chi2(6) tail below this are dropped
    min_fitness: float = 0.3            # ICP fitness (share of points within the final 2 cm gate) below this: dropped
    max_pairs: int = 60                 # the pairs that turned most
    bootstrap: int = 30                 # resamples for the uncertainty
    max_sigma_mm: float = 5.0           # translation directions less certain than this keep the stored value
    min_axis_spread: float = 0.1        # rotation axes spread less (smallest/largest singular value): keep the stored translation


@dataclass
class ProbeConfig:
    """``scanmap probe``: pivot calibration and probed obstacles."""

    rest_min_s: float = 0.5             # a probed point: the tip at rest this long ...
    rest_radius_mm: float = 1.0         # ... within this radius
    min_spread_deg: float = 20.0        # pivot: the probe must turn at least this much
    margin: float = 0.0                 # m added to each side of probed boxes / radii


@dataclass
class TrackerCheckConfig:
    """``scanmap tracker-check``: drift, noise, jumps and frozen stretches of a pose stream."""

    jump_mm: float = 3.0                # step floor; the threshold rises with the stream's own noise
    spike_mm: float = 3.5               # single-sample outlier floor
    jump_deg: float = 0.5               # rotation step floor
    n_sigma: float = 6.0                # threshold = max(floor, n_sigma * noise of the statistic)
    spike_half_width: int = 4           # running median of 2*w+1 samples for spikes
    step_window_s: float = 0.3          # local fits each side of a step (static: mean)
    step_window_linear_s: float = 0.3   # (linear: local quadratic)
    smooth_s: float = 1.0               # trend for drift; noise = deviation from it
    frozen_min_samples: int = 3         # identical poses in a row that make a frozen stretch
    frozen_min_s: float = 0.0
    gap_factor: float = 5.0             # sample interval this many times the median = gap
    settle_mm: float = 0.5              # settled = smoothed position within this of the final one
    final_fraction: float = 0.25        # final position = mean over this last part of the recording
    max_drift_rate_mm_per_min: float = 0.5
    drift_rate_window_s: float = 60.0   # drift rate from at least this final window (at most half the recording)
    max_noise_rms_mm: float = 1.5
    max_frozen_s: float = 0.5
    max_cylinder_mm: float = 2.0        # linear: p99 distance to the fitted line
    length_tol_mm: float = 2.0          # linear: |stroke - nominal|
# -- end calibration --
# ---- reconstruction stages (issue 3: pipelines.poses/clouds/registration/fusion/obstacles/export) ----


@dataclass
class PosesConfig:
    """Tracker priors and fault flags (pipelines.poses)."""
    frozen_min_s: float = 0.06          # identical raw samples for at least this long = frozen
    frozen_tol_m: float = 1e-6          # "identical": position change below this
    jump_step_m: float = 0.004          # a sample-to-sample step this much above the predicted motion = jump edge
    jump_max_s: float = 3.0             # a jump must return within this; otherwise it is a switching bias
    jump_pair_tol_m: float = 0.006      # onset and return steps must cancel within this to be one jump
    max_pose_gap_s: float = 0.1         # frame further than this from valid samples = invalid
    guard_s: float = 0.03               # frames this close to a fault edge are flagged too


@dataclass
class CloudConfig:
    """Depth frame to cloud (pipelines.clouds)."""
    min_range: float = 0.2
    max_range: float = 8.0
    flying_pixel_filter: bool = True
    flying_rel: float = 0.015           # neighbour agrees when |d - d_n| <= max(flying_rel * d, flying_abs)
    flying_abs: float = 0.01
    flying_min_neighbours: int = 4      # of 8
    flying_min_share: float = 0.5       # ... or this share of the valid neighbours, if fewer (at least 2; 0 = off)
    tentative_min_neighbours: int = 0   # fusion also gets pixels failing the flying-pixel test but agreeing with this many neighbours (0 = any; -1 = off), flagged tentative
    tentative_min_incidence_cos: float = 0.0  # tentative points seen more obliquely are dropped (mixed-pixel veils lie along the rays)
    noise_k: float = 0.0                # >0: flying-pixel tolerance grows with sigma ~ noise_k / sqrt(amplitude) [m] (0.134 fits the simulator; off: it let edge junk into the boxes)
    smooth_radius: int = 2              # far pixels move along their rays onto the plane of the depth-consistent points in this window radius (0 = off)
    smooth_min_range: float = 2.5       # m: nearer pixels keep their own point (their noise is below the pixel footprint's detail)
    normal_step: int = 2                # pixels between the differenced neighbours
    normal_smooth: int = 2              # box-filter radius (pixels) of the grid used for normals
    min_incidence_cos: float = 0.08     # drop points seen at grazing incidence (mixed-pixel veils lie along the rays: cos ~ 0)


@dataclass
class RegistrationConfig:
    """Fault repair by ICP and pose graph (pipelines.registration)."""
    enabled: bool = True
    voxels: list[float] = field(default_factory=lambda: [0.04, 0.02, 0.01])   # coarse to fine
    max_iterations: list[int] = field(default_factory=lambda: [30, 20, 15])
    distance_factor: float = 2.5        # max correspondence distance = factor * voxel
    kernel: Literal["tukey", "huber", "cauchy", "none"] = "tukey"
    kernel_scale_factor: float = 1.0    # robust kernel scale = factor * voxel
    min_fitness: float = 0.3            # share of points with a correspondence, else rejected
    max_correction_m: float = 0.08      # corrections larger than this (beyond the prior's doubt) are rejected
    max_correction_deg: float = 3.0
    bias_min_m: float = 0.0015          # a segment correction smaller than this is noise: keep the tracker
    bias_min_deg: float = 0.05
    max_range: float = 4.0              # ICP uses the nearer, more precise points only
    check_frames: int = 0               # healthy frames checked by leave-one-out ICP (reported, not applied)
    refine_healthy: bool = False        # apply ICP to healthy frames too (poses not from a Lighthouse)
    segment_frames: int = 6             # first frames of a segment registered alone; their corrections averaged
    jump_verify_m: float = 0.015        # ICP agreeing with a repaired jump within this keeps the repair
    jump_verify_deg: float = 0.5        # (single-frame ToF ICP is worse than the stream repair)
    expected_pose_error: float = 0.002  # m, used for the obstacle margin


@dataclass
class FusionConfig:
    """Weighted voxel fusion (pipelines.fusion)."""
    voxel_size: float = 0.015
    min_frames: int = 1                 # voxels seen by fewer frames are dropped
    buffer_points: int = 1_000_000      # reduced points buffered before merging into the map
    surface_projection: bool = True     # pull fused points onto the local plane of their neighbourhood
    projection_cells: list[float] = field(default_factory=lambda: [0.04, 0.025])  # passes, coarse to fine
    projection_drop: float = 0.02       # points further than this off the local plane are noise
    tentative_min_frames: int = 3       # tentative voxels (relaxed flying-pixel test) need this many frames ...
    tentative_drop: float = 0.01        # ... and to lie this close to a planar neighbourhood (else dropped)
    carve_max_frames: int = 1           # voxels seen by at most this many frames are checked against free space (0 = off)
    carve_min_votes: int = 2            # ... and dropped if this many other frames looked through them
    carve_tol_rel: float = 0.03         # "through": the frame measured farther by max(rel * range, abs)
    carve_tol_abs: float = 0.05
    tsdf_mesh: bool = False             # also write mesh.ply (open3d.t VoxelBlockGrid)
    tsdf_voxel: float = 0.01


@dataclass
class ObstaclesConfig:
    """Floor and conservative boxes (pipelines.obstacles)."""
    floor_distance: float = 0.015       # RANSAC inlier distance
    floor_max_tilt_deg: float = 20.0    # the floor's normal must be this close to gravity (tracking z)
    floor_clearance: float = 0.02       # points this close above the floor belong to it
    grid: float = 0.02                  # occupancy grid cell for clustering
    min_cluster_points: int = 30        # smaller clusters are sparse noise
    min_cluster_frames: int = 2
    tentative_min_frames: int = 3       # tentative map voxels (relaxed flying-pixel test) are occupied only if this many frames saw them
    margin_extra: float = 0.0           # added to the margin derived from voxel size and registration error
    edge_pixels: float = 1.0            # ... and this many pixel footprints at the range a box was seen from (silhouette pixels the flying-pixel filter took)
    edge_min_cos: float = 0.3           # ... stretched on the surface to r * pitch / max(cos incidence, this) along the ray (nearest camera)
    edge_percentile: float = 75.0       # ... this percentile over the box's points, per box axis
    max_height: float = 3.0             # points higher above the floor are ignored
    min_piece_points: int = 5
    min_box_size: float = 0.01
    fringe_density: float = 0.15        # pieces of >= fringe_min_points: bins along a box axis sparser than this share of the median bin, beyond the dense core, are a fringe of strays (0 = off)
    fringe_min_points: int = 200
    fringe_tolerance: float = 0.01
    fringe_max_share: float = 0.05      # ... unless they are more than this share of the piece's points
    trim_share: float = 0.02              # pieces of >= trim_min_points: points beyond these quantiles (+ tolerance) across the box are strays
    trim_min_points: int = 1000
    trim_tolerance: float = 0.02
    bridge_max_gap: float = 0.3         # thin pieces (table legs, held in pieces by the map) extend up to the box above, if this close (0 = off)
    bridge_max_width: float = 0.15
    merge_gain: float = 0.1             # stacked boxes merge where the box around both is at most this much larger (< 0 = off)
    merge_max_yaw_deg: float = 5.0
    height_split_gain: float = 0.6      # a piece is cut at a height where the boxes of the parts that fall apart take less than this share of its box (0 = off)
    allow_oriented: bool = True         # oriented boxes where much smaller than the gravity-aligned one
    oriented_gain: float = 0.7
    walls: bool = True
    wall_distance: float = 0.03
    wall_thickness: float = 0.05        # points this close to a wall plane (either side) belong to the wall
    wall_min_points: int = 400
    wall_min_length: float = 1.5
    max_walls: int = 8


@dataclass
class ReconstructConfig:
    """Composition switches (pipelines.reconstruct)."""
    stitching: bool = True              # 2D panoramas + homography motions vs the tracker (pipelines.stitching)
    frame_step: int = 1                 # use every n-th frame
    max_frames: int = 0                 # 0 = all
    frame_cache_mb: int = 1024          # decoded frames kept in memory so each is read once, not once per pass (0 = off)
    cloud_cache_mb: int = 1024          # frames' clouds kept from the clouds stage for fusion, so each is made once (0 = off)
    report: bool = True
    exports: list[str] = field(default_factory=lambda: ["sdf", "urdf", "mjcf", "moveit", "json"])
    export_name: str = ""               # prefix of the names in obstacles.xml (MuJoCo); "" = the session's name
    export_floor: bool = True           # obstacles.xml carries the floor plane (false to include it into a scene with its own)

# ---- end of reconstruction stages ----


@dataclass
class Config:
    """The whole configuration; each field is one stage's section."""
    # reconstruction (issue 3)
    poses: PosesConfig = field(default_factory=PosesConfig)
    clouds: CloudConfig = field(default_factory=CloudConfig)
    registration: RegistrationConfig = field(default_factory=RegistrationConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    obstacles: ObstaclesConfig = field(default_factory=ObstaclesConfig)
    reconstruct: ReconstructConfig = field(default_factory=ReconstructConfig)

    stitch: StitchConfig = field(default_factory=StitchConfig)
    simulator: SimulatorConfig = field(default_factory=SimulatorConfig)
    baseline: BaselineConfig = field(default_factory=BaselineConfig)
    hand_eye: HandEyeConfig = field(default_factory=HandEyeConfig)
    stations: StationsConfig = field(default_factory=StationsConfig)
    camera_tracker: CameraTrackerConfig = field(default_factory=CameraTrackerConfig)
    probe: ProbeConfig = field(default_factory=ProbeConfig)
    tracker_check: TrackerCheckConfig = field(default_factory=TrackerCheckConfig)


# ---- loading ----

def _coerce(value, typ, where: str):
    origin = typing.get_origin(typ)
    if dataclasses.is_dataclass(typ):
        if not isinstance(value, dict):
            raise ConfigError(f"{where} must be a table")
        return _build(typ, value, where)
    if origin is typing.Union or (sys.version_info >= (3, 10) and origin is __import__("types").UnionType):
        args = typing.get_args(typ)
        if value is None and type(None) in args:
            return None
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, where)
            except ConfigError:
                pass
        raise ConfigError(f"{where} = {value!r} has the wrong type")
    if origin is typing.Literal:
        if value not in typing.get_args(typ):
            raise ConfigError(f"{where} = {value!r} must be one of {list(typing.get_args(typ))}")
        return value
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where} = {value!r} must be a list")
        args = typing.get_args(typ)
        inner = args[0] if args else typing.Any
        items = [_coerce(v, inner, f"{where}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if typ is typing.Any:
        return value
    if typ is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where} = {value!r} must be true or false")
        return value
    if typ is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where} = {value!r} must be a number")
        return float(value)
    if typ is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where} = {value!r} must be an integer")
        return value
    if typ is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where} = {value!r} must be a string")
        return value
    return value


def _build(cls, values: dict, where: str):
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    for key in values:
        if key not in names:
            raise ConfigError(f"unknown config key {where + '.' if where else ''}{key} (known: {', '.join(sorted(names))})")
    kwargs = {k: _coerce(v, hints[k], f"{where + '.' if where else ''}{k}") for k, v in values.items()}
    return cls(**kwargs)


def _merge(base: dict, extra: dict) -> dict:
    out = dict(base)
    for k, v in extra.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def load_config(path: str | Path | None = None, overrides: dict | None = None) -> Config:
    """The configuration from a TOML file (or the defaults) with ``overrides`` (nested dict) applied."""
    values: dict = {}
    if path is not None:
        try:
            values = tomllib.loads(Path(path).read_text())
        except FileNotFoundError:
            raise ConfigError(f"config file {path} does not exist") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"config file {path} is not valid TOML: {exc}") from None
    if overrides:
        values = _merge(values, overrides)
    return _build(Config, values, "")


def config_to_dict(cfg) -> dict:
    """A plain dict of a config (for reports)."""
    return dataclasses.asdict(cfg)
