"""Tracked objects from their device config: sensor positions in the pose frame libsurvive reports.

The config's `lighthouse_config.modelPoints` are in the device's `trackref` frame. libsurvive
reports poses of the `head` frame (config `head.plus_x/plus_z/position`, or the older
`trackref_from_head` pose), so sensors are expressed in that frame by default: the recordings'
reference poses then compare directly.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from scanmap.errors import ScanmapError


@dataclass
class TrackedObject:
    name: str
    serial: str
    points: np.ndarray            # (n,3) sensor positions in the pose frame
    normals: np.ndarray           # (n,3)
    T_trackref_pose: np.ndarray   # (4,4)
    frame: str = "head"
    imu: dict = field(default_factory=dict)
    # raw sensor id on the USB wire -> index into `points` (-1 = unknown); config `channelMap`
    # lists the raw id of each model point. libsurvive's recordings carry indices already.
    raw_to_index: np.ndarray = field(default_factory=lambda: np.arange(64))

    def map_raw_sensors(self, raw: np.ndarray) -> np.ndarray:
        raw = np.asarray(raw, int)
        ok = (raw >= 0) & (raw < len(self.raw_to_index))
        return np.where(ok, self.raw_to_index[np.clip(raw, 0, len(self.raw_to_index) - 1)], -1)

    @property
    def sensor_count(self) -> int:
        return len(self.points)


def _frame_from_axes(d: dict) -> np.ndarray:
    from scanmap.geometry import make_T
    px = np.asarray(d["plus_x"], float)
    pz = np.asarray(d["plus_z"], float)
    px = px / np.linalg.norm(px)
    pz = pz - px * (px @ pz)
    pz = pz / np.linalg.norm(pz)
    return make_T(np.stack([px, np.cross(pz, px), pz], axis=1), np.asarray(d.get("position", [0, 0, 0]), float))


def _frame_from_pose7(v) -> np.ndarray:
    # older configs: [qx qy qz qw x y z] (checked against the lh1 recording: HMD head frame)
    from scanmap.geometry import T_from_pose7
    v = np.asarray(v, float)
    q = v[:4] / np.linalg.norm(v[:4])
    return T_from_pose7(v[4:7], q)


def pose_frame(cfg: dict, frame: str = "head") -> np.ndarray:
    """T_trackref_<frame> for frame in {"trackref", "head", "imu"} from a device config."""
    if frame == "trackref":
        return np.eye(4)
    if frame in cfg and isinstance(cfg[frame], dict) and "plus_x" in cfg[frame]:
        return _frame_from_axes(cfg[frame])
    key = f"trackref_from_{frame}"
    if key in cfg:
        return _frame_from_pose7(cfg[key])
    return np.eye(4)


def object_from_config(name: str, cfg: dict, frame: str = "head") -> TrackedObject:
    """TrackedObject from a device config dict (the zlib JSON of feature report 0x11)."""
    from scanmap.geometry import invert, transform_points
    try:
        lc = cfg["lighthouse_config"]
        pts = np.asarray(lc["modelPoints"], float).reshape(-1, 3)
        nrm = np.asarray(lc.get("modelNormals", np.zeros_like(pts)), float).reshape(-1, 3)
    except (KeyError, TypeError, ValueError) as e:
        raise ScanmapError(f"device config of {name} lacks lighthouse_config.modelPoints ({e})") from None
    try:        # a hostile config: a frame without plus_z, zero axes, a short pose
        with np.errstate(all="ignore"):
            T = pose_frame(cfg, frame)
        ok = bool(np.all(np.isfinite(T)))
    except (KeyError, TypeError, ValueError, IndexError):
        ok = False
    if not ok:
        raise ScanmapError(f"device config of {name}: its {frame} frame (plus_x/plus_z or trackref_from_{frame}) is malformed")
    Ti = invert(T)
    lut = np.arange(64)
    cmap = lc.get("channelMap")
    if isinstance(cmap, list) and len(cmap) == len(pts):
        try:
            c = np.asarray(cmap, int)
            if c.min() >= 0 and c.max() < 256:
                lut = np.full(max(64, c.max() + 1), -1)
                lut[c] = np.arange(len(c))
        except (TypeError, ValueError, OverflowError):      # e.g. an infinite id: keep the identity map
            pass
    return TrackedObject(name=name, serial=str(cfg.get("device_serial_number", name)),
                         points=transform_points(Ti, pts), normals=nrm @ Ti[:3, :3].T,
                         T_trackref_pose=T, frame=frame, imu=cfg.get("imu", {}), raw_to_index=lut)
