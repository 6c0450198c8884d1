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
    panorama_gamma: float = 0.6       # for the panoramas (amplitude falls with range: lift the far field)
    clahe: bool = False
    clahe_clip: float = 2.0
    # features and homography
    n_features: int = 2000
    contrast_threshold: float = 0.01
    ratio: float = 0.8
    method: typing.Literal["magsac", "ransac", "usac_accurate", "usac_default", "lmeds"] = "magsac"
    threshold_px: float = 2.0
    min_inliers: int = 20
    min_inlier_ratio: float = 0.25
    max_scale: float = 2.0
    max_perspective: float = 0.6
    # panoramas
    merge_groups: bool = True
    max_canvas_factor: float = 4.0    # canvas side <= this times the image side
    max_misalignment_px: float = 4.0  # a frame whose worst pair disagrees more with the chained homographies is left out
    # decomposition
    use_depth_plane: bool = True      # re-fit the homography on the dominant depth plane's matches
    refine_with_depth: bool = True    # PnP refinement on all matches with valid depth
    ambiguity_deg: float = 5.0        # candidate normals closer than this: the tracker breaks the tie
    # consistency against the tracker: a pair is flagged when its rotation or translation disagreement
    # exceeds both the limit and flag_sigma times the image estimate's own 1-sigma uncertainty
    flag_rotation_deg: float = 1.0
    flag_translation_mm: float = 8.0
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
    hand_eye_error_mm: float = 0.0      # perturbs the T_tracker_camera written to session.json
    hand_eye_error_deg: float = 0.0
    latency_ms: float = 0.0             # frame timestamps = exposure time + latency (truth keeps the stored t)
    surface_voxel: float = 0.005        # m, voxel of the observed-surface samples in the truth
# -- end simulator --


@dataclass
class Config:
    """The whole configuration; each field is one stage's section."""
    stitch: StitchConfig = field(default_factory=StitchConfig)
    simulator: SimulatorConfig = field(default_factory=SimulatorConfig)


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
