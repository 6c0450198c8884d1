"""ifm O3D3xx camera over PCIC: decoded frames and the camera model from the calibration chunks."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator

import numpy as np

from devices.ifm import calibration as cal
from devices.ifm.chunks import ChunkError, parse_result
from devices.ifm.pcic import DEFAULT_SCHEMA, PcicClient, PcicError, PcicTimeout, schema_without_intrinsics
from scanmap.errors import DeviceError, ScanmapError, warn
from scanmap.safeio import finite_float


@dataclass
class CameraFrame:
    t_host: float                 # host monotonic clock at arrival
    depth_raw: np.ndarray         # (H, W) uint16 radial distance in units of depth_scale, 0 = invalid
    amplitude: np.ndarray | None  # (H, W) uint16
    confidence: np.ndarray | None  # (H, W) uint8
    depth_scale: float            # metres per depth unit
    frame_count: int
    t_device: float | None        # device clock, seconds (v2+ headers), else None
    camera: object | None = None  # CameraModel when the result carried the calibration chunks


def _to_u16(img: np.ndarray, scale: float = 1.0) -> np.ndarray:
    if img.dtype == np.uint16:
        return img
    v = np.nan_to_num(img.astype(np.float64) * scale, nan=0.0, posinf=0.0, neginf=0.0)
    return np.clip(np.round(v), 0, 65535).astype(np.uint16)


def decode_result(content, t_host: float = 0.0) -> CameraFrame:
    """PCIC result content -> CameraFrame. Raises ChunkError when no distance image is present."""
    ch = parse_result(content)
    d = ch.get(100)
    if d is None:
        raise ChunkError(f"PCIC result without a radial distance chunk (chunks {sorted(ch)})")
    img = d.image()
    if img.ndim != 2:
        raise ChunkError(f"radial distance chunk is not a single-channel image: {img.shape}")
    if img.dtype == np.uint16:
        # O3D: mm; O3R: DistanceResolution metres per unit in the v3 metadata
        scale = finite_float(d.meta.get("DistanceResolution", 0.001), "DistanceResolution", error=ChunkError)
        if not (0 < scale < 1):
            raise ChunkError(f"implausible DistanceResolution {scale}")
        depth = img
    else:                                             # float metres (O3D float format)
        scale = 0.001
        depth = _to_u16(img, 1000.0)
    shape = depth.shape
    amp = None
    for t in (101, 103):
        if t in ch:
            a = ch[t].image()
            if a.shape == shape:
                amp = _to_u16(a)
                break
    conf = None
    if 300 in ch:
        c = ch[300].image()
        if c.shape == shape:
            conf = c if c.dtype == np.uint8 else (c.astype(np.uint32) & 0xFF).astype(np.uint8)
    camera = None
    if 402 in ch:
        try:
            inv, _ = cal.parse_o3d_intrinsic(ch[402].data)
            camera = cal.camera_model_from_bouguet(shape[1], shape[0], inv, depth_scale=scale)
        except ScanmapError as e:          # CalibrationError, or the CameraModel refuses the values
            warn(f"ignoring inverse intrinsic chunk: {e}")
    elif 420 in ch:
        try:
            info = cal.parse_tof_info(ch[420].data)
            camera = cal.camera_model_from_bouguet(shape[1], shape[0], info.inverse, depth_scale=scale)
        except ScanmapError as e:          # CalibrationError, or the CameraModel refuses the values
            warn(f"ignoring TOF_INFO chunk: {e}")
    elif 223 in ch:
        try:
            camera, rms = cal.camera_model_from_unit_vectors(ch[223].image(), depth_scale=scale)
            if rms > 0.5:
                warn(f"camera model fitted to unit vectors leaves {rms:.2f} px rms (distortion not modelled)")
        except (ScanmapError, ValueError) as e:     # a mirrored table gives a CameraModel SessionError
            warn(f"ignoring unit vector chunk: {e}")
    t_dev = d.timestamp_ns * 1e-9 if d.timestamp_ns else (d.timestamp_us * 1e-6 if d.timestamp_us else None)
    return CameraFrame(t_host, depth, amp, conf, scale, d.frame_count, t_dev, camera)


class IfmCamera:
    """Streams CameraFrames from an O3D over PCIC (free-running, or software trigger)."""

    def __init__(self, host: str, port: int, *, timeout: float = 2.0, triggered: bool = False,
                 schema: dict | None = None):
        self.client = PcicClient(host, port, timeout=timeout)
        self.triggered = triggered
        self.schema = schema or DEFAULT_SCHEMA
        self.camera = None

    @property
    def address(self) -> str:
        return f"ifm://{self.client.host}:{self.client.port}"

    def open(self) -> "IfmCamera":
        self.client.connect()
        self.client.output(False)
        try:
            self.client.set_schema(self.schema)
        except PcicError as e:
            reduced = schema_without_intrinsics(self.schema)
            if isinstance(e, PcicTimeout) or reduced == self.schema:
                raise
            # O3D firmware < 1.23 does not know the intrinsic chunks (ifm3d device.cpp)
            warn(f"camera refused the result schema ({e}); retrying without the intrinsic chunks")
            self.schema = reduced
            self.client.set_schema(self.schema)
        self.client._pending.clear()       # results in flight before the schema took effect
        try:                               # results plus asynchronous errors and notifications
            self.client.output(True, errors=True, notifications=True)
        except PcicError as e:
            if isinstance(e, PcicTimeout):
                raise
            warn(f"camera refused p7 ({e}); results only, no asynchronous errors/notifications")
            self.client.output(True)
        return self

    def close(self) -> None:
        try:
            if self.client._fs is not None:
                self.client.output(False)
        except DeviceError:
            pass
        self.client.close()

    def frames(self) -> Iterator[CameraFrame]:
        """Yields frames; a corrupt result is warned about and skipped; connection errors raise."""
        bad = 0
        while True:
            if self.triggered:
                self.client.trigger()
            t_host, content = self.client.next_result()
            try:
                f = decode_result(content, t_host)
            except ChunkError as e:
                bad += 1
                warn(f"skipping corrupt PCIC result: {e}")
                if bad > 50:
                    raise DeviceError(f"{self.address}: 50 corrupt results in a row, last: {e}") from None
                continue
            bad = 0
            if f.camera is not None:
                self.camera = f.camera
            yield f

