"""Cameras by URL scheme: :data:`CAMERAS` and :func:`open_camera`.

* ``ifm://HOST[:PCIC_PORT]`` -> an ifm O3D camera over PCIC (devices.ifm.camera), configured for
  recording over XML-RPC first unless told not to (skipped with a warning if unreachable)
* ``sim`` / ``sim://SESSION_DIR`` -> the PCIC simulator on loopback (devices.ifm.simulator), serving
  a synthetic room or the frames of a recorded session, read by the same PCIC client

A new camera: a class with ``open()``, ``frames()`` (yielding :class:`devices.ifm.camera.CameraFrame`)
and ``close()`` in its own module, and one entry here.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

from devices.ifm.camera import IfmCamera
from devices.ifm.pcic import parse_address
from devices.ifm.simulator import PcicSimulator, frames_from_session, nominal_camera, synthetic_frames
from scanmap.errors import DeviceError


@dataclass
class CameraOptions:
    timeout: float = 2.0               # PCIC read timeout, seconds
    triggered: bool = False            # software-trigger every frame instead of free-running
    xmlrpc: bool = True                # configure an ifm camera for recording before streaming
    xmlrpc_port: int = 80
    frame_rate: float | None = None
    exposure_us: int | None = None
    imager_mode: str | None = None
    resolution: str | None = None
    sim_fps: float = 25.0
    sim_frames: int = 300              # frames of sim://SESSION_DIR to load and loop


@dataclass
class OpenedCamera:
    """A camera ready for the recorder: ``camera`` (not opened yet), what session.json says about it,
    the model to use when the camera sends no calibration, and what to stop when done."""
    camera: object
    info: dict
    fallback_model: Callable = nominal_camera
    _stop: list[Callable[[], None]] = field(default_factory=list)

    def close(self) -> None:
        for stop in self._stop:
            stop()
        self._stop = []


def _ifm(url: str, opts: CameraOptions) -> OpenedCamera:
    host, port = parse_address(url)
    info: dict = {"kind": "ifm-o3d", "address": f"ifm://{host}:{port}"}
    if opts.xmlrpc:
        from devices.ifm.xmlrpc import configure_for_recording

        info["config"] = configure_for_recording(host, opts.xmlrpc_port, frame_rate=opts.frame_rate,
                                                 exposure_us=opts.exposure_us, imager_mode=opts.imager_mode,
                                                 resolution=opts.resolution)
    return OpenedCamera(IfmCamera(host, port, timeout=opts.timeout, triggered=opts.triggered), info)


def _sim(url: str, opts: CameraOptions) -> OpenedCamera:
    src = url[len("sim://"):] if url.startswith("sim://") else ""
    frames, model = frames_from_session(src, opts.sim_frames) if src else synthetic_frames()
    sim = PcicSimulator(frames, model, fps=opts.sim_fps, triggered=opts.triggered).start()
    info = {"kind": "ifm-pcic-simulator", "source": src or "synthetic room", "address": sim.address}
    return OpenedCamera(IfmCamera(sim.host, sim.port, timeout=opts.timeout, triggered=opts.triggered), info,
                        _stop=[sim.stop])


CAMERAS: dict[str, Callable[[str, CameraOptions], OpenedCamera]] = {"ifm": _ifm, "sim": _sim}


def open_camera(url: str, opts: CameraOptions | None = None) -> OpenedCamera:
    """Build the camera for ``url`` (``ifm://HOST[:PORT]``, ``sim`` or ``sim://SESSION_DIR``); raises
    DeviceError for an unknown scheme or a bad address."""
    scheme = url.split("://", 1)[0] if "://" in url else url
    if scheme not in CAMERAS:
        raise DeviceError(f"unknown camera {url!r}; use ifm://HOST[:PORT], sim or sim://SESSION_DIR")
    return CAMERAS[scheme](url, opts or CameraOptions())
