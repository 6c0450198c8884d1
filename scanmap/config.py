"""Typed configuration: one dataclass section per stage, read from a TOML file.

A TOML file holds one ``[section]`` per stage with the fields of that stage's dataclass::

    [fusion]
    voxel_size = 0.01

Unknown sections or keys are errors that name the key, so a typo never silently does nothing.
Stages receive their own section (``run_fusion(clouds, cfg.fusion)``).

Sections are pydantic dataclasses (``dataclass`` below): a TOML file is validated strictly (a string
is not a number, 1 is not true), values are range-checked where a bad one would crash a stage or ask
for unbounded work (``Annotated`` fields), and a section built in code is validated the same way.
"""
from __future__ import annotations

import dataclasses
import functools
import typing
from dataclasses import field
from pathlib import Path
from typing import Annotated, Literal

import pydantic.dataclasses
from pydantic import ConfigDict, Field, ValidationError
from pydantic_core import ArgsKwargs

from scanmap.errors import ConfigError
from scanmap.safeio import read_toml

# validate_assignment: a value set after construction (a CLI option, a test, a bench) keeps the ranges a
# stage relies on; the stages themselves never assign to their sections
_pydantic_dataclass = functools.partial(pydantic.dataclasses.dataclass,
                                        config=ConfigDict(extra="forbid", allow_inf_nan=False,
                                                          validate_assignment=True))


def dataclass(cls):
    """A section: a pydantic dataclass (unknown keys are errors, inf/NaN are not numbers) whose
    constructor (``FusionConfig(voxel_size=-1)``, ``dataclasses.replace``) and attribute assignment
    (``cfg.fusion.voxel_size = -1``, ``cfg.fusion.voxel_sise = 1``) raise a one-line
    :class:`ConfigError` naming the key and the value, like a TOML file does, not pydantic's
    ``ValidationError``."""
    cls = _pydantic_dataclass(cls)
    validated_init, validated_setattr = cls.__init__, cls.__setattr__

    def _config_error(self, exc: ValidationError) -> ConfigError:
        return ConfigError(_message(exc.errors()[0], _prefix(type(self)), type(self)))

    @functools.wraps(validated_init)
    def __init__(self, *args, **kwargs):
        try:
            validated_init(self, *args, **kwargs)
        except ValidationError as exc:
            raise _config_error(self, exc) from None

    @functools.wraps(validated_setattr)
    def __setattr__(self, name, value):
        try:
            validated_setattr(self, name, value)
        except ValidationError as exc:
            raise _config_error(self, exc) from None

    cls.__init__, cls.__setattr__ = __init__, __setattr__
    return cls

# ranges for the fields where a bad value crashes a stage or asks for unbounded work
Pos = Annotated[float, Field(gt=0)]                 # a size, distance, rate or scale
NonNeg = Annotated[float, Field(ge=0)]
Share = Annotated[float, Field(ge=0, le=1)]
Percent = Annotated[float, Field(ge=0, le=100)]
Count = Annotated[int, Field(ge=0, le=1_000_000_000)]
PosCount = Annotated[int, Field(ge=1, le=1_000_000_000)]
Radius = Annotated[int, Field(ge=0, le=64)]         # an image window radius (px): work grows with its square
Step = Annotated[int, Field(ge=1, le=100_000)]      # use every n-th frame, pixel steps


# ---- stage sections: each stage adds its dataclass here and a field in Config below ----


# ---- [stitch]: 2D stitching of amplitude images (pipelines/stitching) ----

@dataclass
class StitchConfig:
    """2D stitching: binning by pose, SIFT + robust homographies, panoramas, decomposition vs tracker."""
    # binning: "view" = position and viewing direction together (predicted overlap with the group's
    # first frame >= min_overlap); "coordinate" = the original rule (|coordinate - first frame's| <= tolerance)
    binning: typing.Literal["view", "coordinate"] = "view"
    min_overlap: Share = 0.5          # view binning: predicted overlap with the group's first frame
    max_baseline_ratio: float = 0.15  # view binning: distance to the first frame / scene depth (parallax)
    bin_axis: typing.Literal["x", "y", "z", "yaw"] = "x"   # coordinate binning: which coordinate
    bin_tolerance: float = 0.1        # coordinate binning: metres (radians for yaw)
    max_group_size: PosCount = 12
    frame_step: Step = 1              # use every n-th frame
    # amplitude to 8 bit
    lo_percentile: Percent = 1.0
    hi_percentile: Percent = 99.0
    gamma: float = 1.0                # for the features
    panorama_gamma: float = 0.0       # for the panoramas; 0 = automatic: the gamma in 0.4..1 putting the median grey
                                      # mid-scale (lifts a ToF far field, leaves a camera image as it is)
    clahe: bool = False
    clahe_clip: float = 2.0
    # each frame is scaled by its own valid pixels' percentiles, so no bright frame darkens the rest:
    # "frame" linear, "log" on log amplitude (a gain is an offset; keeps the far field of a 100:1 frame)
    feature_scaling: typing.Literal["frame", "log"] = "frame"
    # features and homography
    n_features: Annotated[int, Field(ge=1, le=1_000_000)] = 2000
    contrast_threshold: float = 0.01
    ratio: Share = 0.8
    method: typing.Literal["magsac", "ransac", "usac_accurate", "usac_default", "lmeds"] = "magsac"
    threshold_px: Pos = 2.0
    min_inliers: int = 15
    min_inlier_ratio: float = 0.25
    max_scale: float = 2.0
    max_perspective: float = 0.6
    # panoramas
    merge_groups: bool = True
    max_canvas_factor: Annotated[float, Field(gt=0, le=64)] = 4.0  # canvas side <= this times the image side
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
    # pairs matched in a group: each frame with the k frames the tracker predicts to overlap it most
    # (by time without poses), not every pair of the group (0 = every pair): the matching and motion
    # estimation grow as k n, not n^2 / 2
    pair_neighbours: Count = 4
    # frames stitched at most this many a second (0 = every frame_step-th frame): at 5, a 15 Hz camera's
    # every third frame, a third of the SIFT and matching; off by default: on the 15 Hz TUM slice the
    # pairs three frames apart disagree more with the mocap (median 1.0 instead of 0.6 deg)
    max_rate_hz: NonNeg = 0.0
    # SIFT on the feature image resized by this (1 = full size); keypoints in full-size pixels
    feature_scale: Annotated[float, Field(gt=0, le=1)] = 1.0
    # a posed frame is stitched only where at least this share of its view is new against the last
    # stitched frame (predicted from the tracker at the scene depth; 0 = every frame): a panorama needs
    # each view once, and SIFT and the matching cost go with the frames
    min_new_view: Share = 0.0
    # SIFT on at most this many pixels: a larger feature image is resized (area averaging) to this many,
    # keypoints in full-size pixels (0 = full size). 100 000 leaves a ToF camera's image (352 x 264,
    # 176 x 132) as it is and takes a 640 x 480 one to 365 x 274: a third of SIFT's pixels
    feature_max_pixels: Annotated[int, Field(ge=0)] = 100_000
# -- end stitch --


# -- simulator (devices/simulator; `scanmap simulate`) --
@dataclass
class SimulatorConfig:
    """Ground-truth simulator of a tracked ToF scan (see docs/truth-format.md)."""

    seed: int = 0
    frames: Annotated[int, Field(ge=1, le=1_000_000)] = 80
    faults: typing.Literal["none", "jumps", "all"] = "all"
    frame_rate: Pos = 5.0               # Hz (camera)
    tracker_rate: Pos = 250.0           # Hz
    speed_min: float = 0.2              # m/s, hand-held walking speed range
    speed_max: float = 0.5
    obstacles: int | None = None        # 4..8; None = random per seed
    jitter_mm: float | None = None      # tracker jitter; None = random per seed in 0.1-0.8 mm
    static: bool = False                # camera held still (tripod) for the whole recording
    motion: typing.Literal["walk", "calibration"] = "walk"  # hand-held walk round the cell, or waved about three axes
    hand_eye_error_mm: float = 0.0      # perturbs the T_tracker_camera written to session.json
    hand_eye_error_deg: float = 0.0
    latency_ms: float = 0.0             # frame timestamps = exposure time + latency (truth keeps the stored t)
    surface_voxel: Pos = 0.005          # m, voxel of the observed-surface samples in the truth
    png_compression: Annotated[int, Field(ge=0, le=9)] = 1  # 0-9: zlib level of the session's PNGs (9 for bundled samples)
    exposure_change: float = 1.0        # 1..4: max/min of the camera's per-frame exposure factor (1 = constant)
    close_passes: int = 0               # times the camera leans in to 0.35-0.6 m of what it looks at
    robot: bool = False                 # a robot arm in the cell (devices/simulator/robot_arm.py)
    draw_timing: bool = True            # faults "all": tracker rate (30-1000 Hz), stamp jitter, dropped samples per seed
    reference: bool = False             # a static reference tracker in the cell (session/poses_reference.csv; issue 20)
    reference_moves_mm: NonNeg = 0.0    # bad input: the reference is pushed this far during the recording (0 = static)
    resolve_seed: int | None = None     # the base stations re-solved since recording `seed`: same cell, path and reference; tracking frame, faults and jitter drawn from this
    scene: typing.Literal["classic", "clutter", "mixed"] = "classic"  # scene family (devices/simulator/scenes.py); mixed: drawn per seed


@dataclass
class BaselineConfig:
    """The tracker-only baseline (pipelines/baseline.py) that `scanmap evaluate` scores beside a result."""

    voxel_size: Pos = 0.01              # m, map voxel
    max_range: float = 0.0              # m, drop points farther from the camera (0 = keep all)
# -- end simulator --


# -- calibration and tracker diagnostics (pipelines/calibration, pipelines/tracker_check; issue 7) --
@dataclass
class HandEyeConfig:
    """``scanmap calibrate hand-eye``: T_base_tool_i X = Y T_vr_tracker_i."""

    sigma_mm: Pos = 0.3                 # tracker noise per reading: residual scale of the refinement
    sigma_deg: Pos = 0.05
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

    count: Annotated[int, Field(ge=1, le=100_000)] = 20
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

    voxel: Pos = 0.03                   # m, ICP downsampling
    max_correspondence: float = 0.08    # m, ICP correspondence gate
    robust_kernel: bool = False         # Tukey kernel in the point-to-plane ICP (not better on average in the bench)
    flying_pixel_filter: bool = True    # drop mixed pixels at depth edges before ICP (they bias every pair alike; what is one: [clouds] flying_*)
    frame_step: Step = 1                # use every n-th frame
    pair_gap: Step = 8                  # a frame is paired with the next this many frames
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
    max_pairs: PosCount = 60            # the pairs that turned most
    bootstrap: Annotated[int, Field(ge=0, le=100_000)] = 30  # resamples for the uncertainty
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
    spike_half_width: Annotated[int, Field(ge=1, le=10_000)] = 4  # running median of 2*w+1 samples for spikes
    step_window_s: Pos = 0.3            # local fits each side of a step (static: mean)
    step_window_linear_s: Pos = 0.3     # (linear: local quadratic)
    smooth_s: Pos = 1.0                 # trend for drift; noise = deviation from it
    frozen_min_samples: int = 3         # identical poses in a row that make a frozen stretch
    frozen_min_s: float = 0.0
    gap_factor: Pos = 5.0               # sample interval this many times the median = gap
    settle_mm: float = 0.5              # settled = smoothed position within this of the final one
    final_fraction: Annotated[float, Field(gt=0, le=1)] = 0.25  # final position = mean over this last part of the recording
    max_drift_rate_mm_per_min: float = 0.5
    drift_rate_window_s: Pos = 60.0     # drift rate from at least this final window (at most half the recording)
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
    time_offset: typing.Union[float, typing.Literal["auto"]] = "auto"  # s (frame stamped t taken at tracker t + offset); auto = estimated
    time_offset_search_s: float = 0.1   # auto: searched over +-this
    time_offset_pairs: int = 60         # auto: frame pairs registered to each other (at most)
    time_offset_max_sigma_s: float = 0.02  # auto: a less certain estimate means the motion cannot tell (stays 0); below it the 3-sigma test decides
    time_offset_min_s: float = 0.001    # auto: applied when at least this (and observable, halves agreeing)
    time_offset_weighted: bool = False  # auto: pairs' rotations weighted by their information (translation marginalised)
    time_offset_halves_tol_s: float = 0.005  # auto: applied only if the first and the second half of the pairs agree within this or 6 sigma (a half's sigma is ~1.4 sigma)
    time_offset_icp_levels: int = 2     # auto: the frame pairs are registered at this many coarsest [registration] voxels (rotation only: the finest adds little)
    time_offset_depth: bool = True      # auto: first the depth consistency of healthy frame pairs over the offset (translation too); the rotation fit where it cannot tell
    time_offset_depth_max_sigma_s: float = 0.01  # auto: the depth's estimate is taken only this certain (jackknife; 1-7 ms on seeds 621-630 and the TUM slice, 16 ms for a still camera's jitter)


@dataclass
class CloudConfig:
    """Depth frame to cloud (pipelines.clouds)."""
    min_range: NonNeg = 0.2
    max_range: Pos = 8.0
    flying_pixel_filter: bool = True
    flying_rel: float = 0.015           # neighbour agrees when |d - d_n| <= max(flying_rel * d, flying_abs)
    flying_abs: float = 0.01
    flying_min_neighbours: int = 4      # of 8
    flying_min_share: Share = 0.5       # ... or this share of the valid neighbours, if fewer (at least 2; 0 = off)
    tentative_min_neighbours: int = 0   # fusion also gets pixels failing the flying-pixel test but agreeing with this many neighbours (0 = any; -1 = off), flagged tentative
    tentative_min_incidence_cos: float = 0.0  # tentative points seen more obliquely are dropped (mixed-pixel veils lie along the rays)
    noise_k: float = 0.0                # >0: flying-pixel tolerance grows with sigma ~ noise_k / sqrt(amplitude) [m] (0.134 fits the simulator; off: it let edge junk into the boxes)
    smooth_radius: Radius = 2           # far pixels move along their rays onto the plane of the depth-consistent points in this window radius (0 = off)
    smooth_min_range: float = 2.5       # m: nearer pixels keep their own point (their noise is below the pixel footprint's detail)
    normal_step: Annotated[int, Field(ge=1, le=64)] = 2  # pixels between the differenced neighbours
    normal_smooth: Radius = 2           # box-filter radius (pixels) of the grid used for normals
    min_incidence_cos: float = 0.08     # drop points seen at grazing incidence (mixed-pixel veils lie along the rays: cos ~ 0)


@dataclass
class RegistrationConfig:
    """Fault repair by ICP and pose graph (pipelines.registration)."""
    enabled: bool = True
    voxels: Annotated[list[Pos], Field(min_length=1, max_length=8)] = field(default_factory=lambda: [0.04, 0.02, 0.01])  # coarse to fine
    max_iterations: Annotated[list[PosCount], Field(min_length=1, max_length=8)] = field(default_factory=lambda: [30, 20, 15])
    distance_factor: Pos = 2.5          # max correspondence distance = factor * voxel
    kernel: Literal["tukey", "huber", "cauchy", "none"] = "tukey"
    kernel_scale_factor: Pos = 1.0      # robust kernel scale = factor * voxel
    min_fitness: Share = 0.3            # share of points with a correspondence, else rejected
    max_correction_m: float = 0.08      # corrections larger than this (beyond the prior's doubt) are rejected
    max_correction_deg: float = 3.0
    bias_min_m: float = 0.0015          # a segment correction smaller than this is noise: keep the tracker
    bias_min_deg: float = 0.05
    max_range: Pos = 4.0                # ICP uses the nearer, more precise points only
    check_frames: int = 0               # healthy frames checked by leave-one-out ICP (reported, not applied)
    refine_healthy: bool = False        # apply ICP to healthy frames too (poses not from a Lighthouse)
    segment_frames: PosCount = 6        # first frames of a segment registered alone; their corrections averaged
    expected_pose_error: float = 0.002  # m, used for the obstacle margin
    neighbours: int = 6                 # trusted frames (nearest in time) a frame's pose is checked against
    min_neighbours: int = 2             # a correction must clearly improve the consistency with this many
    consistency_tau_m: float = 0.03     # point-to-plane residuals beyond this are not the same surface
    consistency_radius_m: float = 0.05  # a point overlaps a neighbour frame within this distance
    consistency_min_points: int = 50    # overlapping points needed to compare with a neighbour
    consistency_points: int = 1500      # points of a frame used for the consistency check
    improve_ratio: float = 0.6          # "clearly improves": misfit at most this share of the prior's
    accept_factor: float = 2.5          # "consistent": misfit at most this times the trusted frames' typical ...
    accept_min_m: float = 0.0015        # ... and at least this
    screen_factor: float = 3.0          # a trusted frame above this times the typical misfit ...
    screen_min_m: float = 0.002         # ... and above this is checked like a hinted frame
    min_constraint: float = 0.002       # smallest eigenvalue of the scaled point-to-plane information per point (1/6 = isotropic)
    correlated_points: float = 25.0     # points per independent residual (for the reported sigma)
    constraint_ratio: float = 0.5       # a frame is also constrained when its pair constraint is this share of the trusted frames' median ...
    constraint_floor: float = 0.0005    # ... but never below this (a plane, a corridor)
    pooled_ratio: Pos = 0.8             # a segment's correction must cut the checked frames' median misfit to this share
    overlap_ratio: Share = 0.7          # "consistent" also needs an overlap share at least this times the trusted frames' typical
    vote_agree_m: Pos = 0.005           # a segment's bias votes fused only where they agree with the medoid vote within this ...
    vote_agree_deg: Pos = 0.3           # ... and this, on their own frames
    give_up_after: int = 3              # frames of an unconfirmed segment left out against the same trusted frames
                                        # before its further frames with those neighbours are left out unchecked (0 = check all)
    jump_doubt_m: Pos = 0.005           # a jump frame's prior (offset removed by the stream) is this certain: its repair keeps
                                        # the prior along directions the depth determines less well (_keep_prior_where_weak)
    step_model_share: Share = 0.75      # a step segment's correction turns each frame about itself only where that is more
                                        # consistent on this share of its far frames, else it is one rigid transform (_step_model)
    drift_frames: int = 0               # frames spread along a stretch of trusted frames checked against trusted frames outside
                                        # it for a slow drift (pipelines.stretch_drift; 0 = no check; 8 fixed session 13's seed
                                        # 39400 with a reference, 1.46 -> 0.84 mm, but applied on 0 of 16 stretches of 12 fresh
                                        # seeds for +28 % reconstruct CPU: off until it pays)
    drift_sigma_m: Pos = 0.0005         # ... each check's error beyond ICP's own (the tracker's noise, ICP on ToF depth)
    drift_alpha: Share = 0.001          # ... a drift is corrected only where its fit is significant at this level
    texture: bool = False               # keypoints of the amplitude image lifted by the depth: a last vote on a segment's bias the depth leaves unconfirmed (pipelines.texture); off: decided on none of 5 fresh seeds at texture_max_sigma_m
    texture_partners: PosCount = 4      # trusted frames (nearest in view) each pooled segment frame is matched with
    texture_frames: PosCount = 12       # segment frames pooled, spread over the segment
    texture_inlier_m: Pos = 0.02        # a 3-D match agrees with a rigid motion (its pair's, then the segment's) within this
    texture_min_inliers: PosCount = 40
    texture_max_sigma_m: Pos = 0.002    # the pooled fit decides only where no direction is less certain (rotation at the scene's distance)
    texture_sigma_px: Pos = 1.0         # keypoint position noise across its ray ...
    texture_sigma_range_m: Pos = 0.003  # ... and the depth's along it, plus a share of the range
    texture_sigma_range_rel: Pos = 0.006


@dataclass
class FusionConfig:
    """Weighted voxel fusion (pipelines.fusion)."""
    voxel_size: Pos = 0.015
    min_frames: int = 1                 # voxels seen by fewer frames are dropped
    buffer_points: Annotated[int, Field(ge=1000, le=100_000_000)] = 1_000_000  # reduced points buffered before merging into the map
    surface_projection: bool = True     # pull fused points onto the local plane of their neighbourhood
    projection_cells: list[Pos] = field(default_factory=lambda: [0.04, 0.025])    # passes, coarse to fine
    projection_drop: float = 0.02       # points further than this off the local plane are noise
    tentative_min_frames: int = 3       # tentative voxels (relaxed flying-pixel test) need this many frames ...
    tentative_drop: float = 0.01        # ... and to lie this close to a planar neighbourhood (else dropped)
    carve_max_frames: int = 1           # voxels seen by at most this many frames are checked against free space (0 = off)
    carve_min_votes: int = 2            # ... and dropped if this many other frames looked through them
    carve_tol_rel: float = 0.03         # "through": the frame measured farther by max(rel * range, abs)
    carve_tol_abs: float = 0.05
    tsdf_mesh: bool = False             # also write mesh.ply (open3d.t VoxelBlockGrid)
    tsdf_voxel: Pos = 0.01


@dataclass
class ObstaclesConfig:
    """Floor and conservative boxes (pipelines.obstacles)."""
    floor_distance: Pos = 0.015         # RANSAC inlier distance
    floor_max_tilt_deg: float = 10.0    # the floor's normal must be this close to gravity (tracking z; 45 deg around the cameras' mean up where gravity is not known)
    floor_normal_deg: float = 30.0      # floor candidates are fitted to the map points whose normals are this close to up or down
    floor_min_area_m2: float = 0.5      # ... and must be this large (and a quarter of the largest level plane); the lowest is the floor
    floor_planes: int = 8               # RANSAC planes tried
    floor_band: float = 0.05            # RANSAC inlier band of floor candidates (a far floor is cm thick in a real map)
    floor_max_clearance: float = 0.05   # floor_clearance grows to the floor's own spread (90th percentile), at most this
    floor_max_below: float = 0.02       # share of the map allowed more than floor_below_depth below the floor (else it is a table top)
    floor_below_depth: float = 0.05
    gravity_frames: list[str] = field(default_factory=lambda: ["lighthouse", "openvr_zup", "sim_world", "tum_world"])  # tracking frames whose z is up (else the cameras' mean up is a weak hint)
    floor_clearance: float = 0.02       # points this close above the floor belong to it
    grid: Pos = 0.02                    # occupancy grid cell for clustering
    min_cluster_points: int = 30        # smaller clusters are sparse noise
    min_cluster_frames: int = 1         # occupied points seen by fewer frames make no obstacle (2 on simulated cell 66619: excess 0.089 -> 0.070 m3, coverage 99.30 -> 98.68 %: a surface seen once is often real)
    tentative_min_frames: int = 3       # tentative map voxels (relaxed flying-pixel test) are occupied only if this many frames saw them
    margin_extra: float = 0.0           # added to the margin derived from voxel size and registration error
    edge_pixels: float = 1.0            # ... and this many pixel footprints at the range a box was seen from (silhouette pixels the flying-pixel filter took)
    edge_min_cos: float = 0.3           # ... stretched on the surface to r * pitch / max(cos incidence, this) along the ray (nearest camera)
    edge_percentile: Percent = 75.0     # ... this percentile over the box's points, per box axis
    max_height: Pos = 3.0               # points higher above the floor are ignored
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
    wall_min_length: Pos = 1.5
    max_walls: int = 8
    max_boxes: int = 64                 # box budget: the cheapest merges (least added volume) until at most this many boxes remain
    max_excess_m3: float = 0.0          # ... unless reaching max_boxes would add more empty volume than this (0 = no limit)
    merge_neighbours: int = 8           # ... candidate pairs: each box with its nearest boxes
    budget_regroup_rounds: Count = 1    # ... then passes of moves between the merged boxes (a box split in two, another pair merged) that shrink the empty space, checked on exact volumes (regroup.py; 0 = off)
    cover_noise_points: int = 2         # occupied points no box holds get a box, unless in a clump of at most this many (isolated noise)
    frame: str = "auto"                 # exports in: map, floor (z up from the fitted floor, origin on it), robot (base frame from calibration); auto = robot with a calibration, else map
    calibration: str = ""               # CAL.json of `scanmap calibrate hand-eye` (holds T_base_vr)
    crop: list[float] = field(default_factory=list)  # x0, y0, z0, x1, y1, z1 in the export frame: only this workspace makes obstacles
    robot_urdf: str = ""                # the robot, carved out of its own map (needs the calibration)
    robot_joints: str = ""              # CSV: a header of joint names (optionally t first), one line per configuration
    robot_margin: float = 0.03          # robot links inflated by this much carve map points
    octomap: bool = True                # obstacles.bt (needs octomap-python)
    voxels: bool = True                 # obstacles.binvox
    occupancy_resolution: float = 0.04  # cell of obstacles.bt / .binvox (m; 0 = grid): rays cost ~1/res^2, MoveIt maps are 2.5-5 cm
    corner_cut_gain: float = 0.05       # a piece whose corners are empty (and not behind a seen surface) becomes a cross of two boxes where that saves this share of its footprint (0 = off)
    corner_cut_min_m3: float = 0.003    # ... and at least this volume
    corner_cut_min_points: int = 200    # ... pieces of at least this many points
    corner_behind_cos: Share = 0.3      # ... unless the corner lies behind the surface next to it (median cosine between its side-facing points' normals and the way to it below -this: a box's unseen inside)
    corner_strays: Share = 0.002        # ... a few stray points in a corner (this share of the piece's) do not keep it: they get cover boxes
    refine_min_m3: float = 0.002        # pieces whose box (+ grid) holds less than this skip the height cuts and the oriented box (all they could save; speed; 0 = all try)
    ransac_points: int = 10000          # floor and wall planes are scored on at most this many random points (their inliers then come from all)
    yaw_snap_gain: float = 0.0          # a piece's box turns onto the grid's axes where its footprint grows by at most this share (a yaw from noise differs between sessions; 0 = off)
    wall_sample: int = 100000           # walls are sought on at most this many random points of the map (0 = all; the walls then take their points from all)
    budget_union: bool = True           # the budget's last merges (from 2 x max_boxes boxes on) cost the empty space they add to the union of all boxes (what other boxes hold is free; on a lattice); false: over the pair's union only
    budget_cost_step: float = 0.0       # budget merges whose costs lie within this factor (1 + step) rank alike, a geometric tie-break orders them (a second session's slightly other costs keep the order; 0 = by cost alone)
    footprint_max_parts: int = 4        # a piece box with the floor seen inside its footprint (an L, a U of panels) becomes at most this many boxes covering its footprint's cells (corners.py's cross first; 0 or 1 = off)
    footprint_max_rects: int = 40       # ... unless the footprint takes more maximal rectangles than this to cover (ragged: not worth it)
    footprint_seen_share: Share = 0.3   # ... a region of its footprint without points is free where the floor was seen in this share of it (the rest: its panels' shadow)
    snap_grid: NonNeg = 0.0             # m: the final boxes grow outward to a grid of this pitch in the floor frame (fixed in the cell by a reference tracker), so two sessions' boxes coincide (#20; 0 = off)
    snap_yaw_deg: NonNeg = 1.0          # ... and their yaw is rounded to this step (0 = kept)
    budget_near_m: NonNeg = 0.03        # the budget's merges weigh the empty space they add within this of an occupied point by budget_near_weight (it hugs the obstacles; 0 = all counts in full)
    budget_near_weight: Annotated[float, Field(gt=0, le=1)] = 0.1   # ... what such space costs against the space farther out (1 = all alike)
    floor_bump_sigma: NonNeg = 4.0      # low obstacles inside the floor's clearance (cables): floor cells this many local noise sigmas above their local background (0 = off) ...
    floor_bump_min_m: NonNeg = 0.003    # ... and at least this high (the map's height resolution) ...
    floor_bump_min_cells: PosCount = 12  # ... in connected runs of at least this many grid cells (noise raises cells one by one)
    floor_bump_window: Pos = 0.18       # ... the background: a median over this square (wider than twice a cable)
    footprint_facing_share: Share = 0.15  # an empty region of a footprint cover (footprint.py) is not behind the surface next to it where this share of that surface's points face it (a thin panel's inner face, seen from inside)
    footprint_faced_share: Share = 0.25   # ... and a region without the floor seen is free where this share of that surface's points face into it (a tall guard's inside seen through its open side; 0 = off): a thin panel seen from both sides alike gives 0.5, from outside only 0
    oriented_faces: bool = True         # a piece's oriented box may take the frame of its faces' normals (orient.py: a tipped crate), where that is smaller than on its points' principal axes
    oriented_faces_gain: float = 0.85   # ... where it holds less than this share of the gravity-aligned box's volume (oriented_gain: on the principal axes)
    yaw_from_facing: bool = False       # a round piece seen from one side takes the yaw of its normals' mean direction where its footprint is at most 25 % larger than the minimum-area one (the hull's yaw follows a few strays at the arc's ends: #20's pairs 91.2 -> 93.0 and 86.4 -> 88.5 % within 3 mm; costs a little excess, so off)
    wall_min_fill: Share = 0.3          # a wall's points fill at least this share of its face's 10 cm cells (a pipe on two posts is a plane, not a wall; 0 = off)
    wall_min_facing: Share = 0.5        # ... and at least this share of its points' normals lie within 60 deg of its normal (a surface: a shelf's front plane is edges, board tops and post sides; 0 = off)


@dataclass
class ReconstructConfig:
    """Composition switches (pipelines.reconstruct)."""
    stitching: bool = True              # 2D panoramas + homography motions vs the tracker (pipelines.stitching)
    frame_step: Step = 1                # use every n-th frame
    max_frames: Count = 0               # 0 = all
    frame_cache_mb: int = 1024          # decoded frames kept in memory so each is read once, not once per pass (0 = off)
    cloud_cache_mb: int = 768           # frames' clouds kept from the clouds stage for fusion, so each is made once (0 = off)
    report: bool = True
    exports: list[str] = field(default_factory=lambda: ["sdf", "urdf", "mjcf", "moveit", "json"])
    export_name: str = ""               # model name and name prefix of the obstacle exports (sdf, urdf, xml, scene); "" = the session's name
    export_floor: bool = True           # obstacles.xml carries the floor plane (false to include it into a scene with its own)
    workers: Count = 0                  # threads for the independent stages of one session (2: stitching runs beside the clouds, registration, fusion and obstacles); 0 = one per core (in a batch: the worker's share of them), at most 2


@dataclass
class ReportConfig:
    """The verdict of report.html (pipelines.report_html): below these a scan is not handed to a planner."""
    min_used_share: Share = 0.5         # frames placed by the registration, share of all
    min_map_points: Count = 1000
    max_implausible_share: Share = 0.3  # leave-one-out ICP checks that disagree with the poses
    min_obstacle_coverage: Share = 0.98  # with a truth: share of the true obstacle surface inside boxes
    max_position_rmse_mm: Pos = 15.0    # with a truth: camera position RMSE
    max_below_floor_share: Share = 0.02  # map points more than below_floor_m under the fitted floor: the floor is doubtful
    below_floor_m: Pos = 0.05
    view3d_points: Annotated[int, Field(ge=1000, le=1_000_000)] = 30_000  # map points drawn in the 3D view (decimated on a grid)

# ---- end of reconstruction stages ----


@dataclass
class ReferenceConfig:
    """A static reference tracker's stream (pipelines.reference; issue 20): camera poses relative to it."""
    enabled: bool = True                # use the session's poses_reference.csv when it has one
    move_tol_mm: Pos = 1.0              # the reference moved: its smoothed positions lie this far apart (or their measured noise's spread, if larger) in a segment
    change_tol_mm: Pos = 0.3            # a change of the reference's pose smaller than this (at the camera) is not a change of tracking frame
    explain_tol_mm: Pos = 1.5           # a change while the camera tracked is a change of frame if the camera's step agrees within this (or 30 %)
    jump_step_mm: Pos = 2.0             # smallest step of the reference looked for (faults.step_edges; raised to 6x its noise)
    outlier_mm: Pos = 2.0               # samples this far (or 5x the noise) from their segment's pose are not used for it
    smooth_s: Pos = 0.5                 # window of the smoothed position of the motion test
    min_samples: Annotated[int, Field(ge=3)] = 20  # a stretch with fewer clean samples has no pose of its own
    regain_window_s: NonNeg = 0.5       # a camera loss ending this close to a change of the reference's pose explains it
    camera_smooth_s: NonNeg = 0.1       # the camera's positions at its frames: local quadratic fits over +-this (0 = raw samples)
    camera_jitter_tau_s: Pos = 0.02     # the tracker's jitter is correlated over about this (samples closer count as one)
    fixed_grid: bool = True             # fuse the map on a voxel grid fixed to the reference (sessions of one cell sample alike)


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
    report: ReportConfig = field(default_factory=ReportConfig)

    stitch: StitchConfig = field(default_factory=StitchConfig)
    simulator: SimulatorConfig = field(default_factory=SimulatorConfig)
    baseline: BaselineConfig = field(default_factory=BaselineConfig)
    hand_eye: HandEyeConfig = field(default_factory=HandEyeConfig)
    stations: StationsConfig = field(default_factory=StationsConfig)
    camera_tracker: CameraTrackerConfig = field(default_factory=CameraTrackerConfig)
    probe: ProbeConfig = field(default_factory=ProbeConfig)
    tracker_check: TrackerCheckConfig = field(default_factory=TrackerCheckConfig)
    reference: ReferenceConfig = field(default_factory=ReferenceConfig)   # issue 20


# ---- loading ----

def _build(cls, values, where: str):
    """A section (or the whole Config) from a TOML table, validated strictly; ConfigError names the key."""
    if not isinstance(values, dict):
        raise ConfigError(f"{where} must be a table")
    names = [f.name for f in dataclasses.fields(cls)]
    prefix = where + "." if where else ""
    for key in values:
        if key not in names:
            raise ConfigError(f"unknown config key {prefix}{key} (known: {', '.join(sorted(names))})")
    hints = typing.get_type_hints(cls, include_extras=True)
    kwargs = {}
    for key, value in values.items():
        if dataclasses.is_dataclass(hints[key]):
            value = _build(hints[key], value, prefix + key)
        elif isinstance(value, list) and _is_tuple(hints[key]):
            value = tuple(value)            # TOML has arrays only
        kwargs[key] = value
    self = cls.__new__(cls)
    try:
        # strict: TOML's "0.02" is not a number and 1 is not true (an int still passes for a float)
        cls.__pydantic_validator__.validate_python(ArgsKwargs((), kwargs), self_instance=self, strict=True)
    except ValidationError as exc:
        raise ConfigError(_message(exc.errors()[0], prefix)) from None
    return self


def _prefix(cls) -> str:
    """``"fusion."`` for FusionConfig (the section's key in Config), ``""`` for Config and unknown classes."""
    hints = typing.get_type_hints(Config)
    return next((f"{f.name}." for f in dataclasses.fields(Config) if hints[f.name] is cls), "")


def _is_tuple(typ) -> bool:
    if typing.get_origin(typ) is Annotated:
        typ = typing.get_args(typ)[0]
    return typing.get_origin(typ) is tuple


_TYPE_WORDS = {"float": "a number", "int": "an integer", "bool": "true or false", "string": "a string",
               "list": "a list", "tuple": "a list", "finite": "finite"}


def _message(err: dict, prefix: str, cls=None) -> str:
    """One line from pydantic's first error: ``key = value must be ...``."""
    loc = [str(p) for p in err["loc"] if p != "__dataclass__"]
    names = [f.name for f in dataclasses.fields(cls)] if cls is not None else []
    if loc and loc[0].isdigit() and int(loc[0]) < len(names):     # a positional argument
        loc[0] = names[int(loc[0])]
    where = prefix + ".".join(p for p in loc if not p.isdigit()) + "".join(f"[{p}]" for p in loc if p.isdigit())
    value = err.get("input")
    shown = repr(value) if len(repr(value)) <= 60 else repr(value)[:60] + "..."
    kind = err["type"]
    if kind in ("unexpected_keyword_argument", "no_such_attribute"):
        known = f" (known: {', '.join(sorted(names))})" if len(loc) == 1 and names else ""
        return f"unknown config key {where}{known}"
    if kind == "unexpected_positional_argument":
        return f"{prefix.rstrip('.') or 'Config'}: too many positional values ({shown})"
    if kind == "missing" and loc and loc[-1].isdigit():      # a tuple given too few items
        return f"{where.rsplit('[', 1)[0]} = {shown} has too few items"
    if kind == "literal_error":
        return f"{where} = {shown} must be one of {err['ctx']['expected']}"
    for word, text in _TYPE_WORDS.items():
        if kind.startswith(word):
            return f"{where} = {shown} must be {text}"
    return f"{where} = {shown} {err['msg'].replace('Input should', 'must').replace('List should', 'must').replace('Tuple should', 'must')}"


def _merge(base: dict, extra: dict) -> dict:
    out = dict(base)
    for k, v in extra.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def load_config(path: str | Path | None = None, overrides: dict | None = None) -> Config:
    """The configuration from a TOML file (or the defaults) with ``overrides`` (nested dict) applied."""
    values: dict = {}
    if path is not None:
        values = read_toml(path, f"config file {path}", ConfigError)
    if overrides:
        values = _merge(values, overrides)
    return _build(Config, values, "")


def config_to_dict(cfg) -> dict:
    """A plain dict of a config (for reports)."""
    return dataclasses.asdict(cfg)
