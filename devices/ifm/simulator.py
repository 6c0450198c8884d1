"""A PCIC camera simulator on loopback: serves depth/amplitude/confidence frames over the real protocol.

Frames come from an existing scanmap session directory (:func:`frames_from_session`) or from a small
synthetic room (:func:`synthetic_frames`). The server speaks PCIC V3 (``p``, ``c``, ``t``, ``V?``,
``I?``), free-running at ``fps`` or software-triggered, and sends the calibration chunks 400/401/402
built from the camera model. Fault hooks (``disconnect_after``, ``stall_after``) let tests exercise
the client's reconnect and timeout paths.
"""
from __future__ import annotations

import json
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from devices.ifm import chunks as C
from devices.ifm.pcic import DEFAULT_SCHEMA, MAX_FRAME, PcicError, encode_frame, parse_header, split_frame
from scanmap.errors import DeviceError

# PCIC blob ids -> chunk types
BLOB_CHUNKS = {
    "distance_image": 100,
    "normalized_amplitude_image": 101,
    "amplitude_image": 103,
    "confidence_image": 300,
    "all_unit_vector_matrices": 223,
    "extrinsic_calibration": 400,
    "intrinsic_calibration": 401,
    "inverse_intrinsic_calibration": 402,
}


@dataclass
class SimFrame:
    depth_mm: np.ndarray          # (H, W) uint16 radial distance, 0 = invalid
    amplitude: np.ndarray         # (H, W) uint16
    confidence: np.ndarray        # (H, W) uint8, bit 0 set = invalid


def nominal_camera(width: int = 352, height: int = 264, hfov_deg: float = 60.0, vfov_deg: float = 45.0):
    """O3D303 datasheet field of view as an undistorted pinhole model."""
    from scanmap.camera import CameraModel

    fx = (width / 2) / np.tan(np.radians(hfov_deg) / 2)
    fy = (height / 2) / np.tan(np.radians(vfov_deg) / 2)
    return CameraModel(width=width, height=height, fx=float(fx), fy=float(fy),
                       cx=(width - 1) / 2, cy=(height - 1) / 2)


def _pinhole_rays(camera) -> np.ndarray:
    iy, ix = np.indices((camera.height, camera.width), dtype=np.float64)
    v = np.stack([(ix - camera.cx) / camera.fx, (iy - camera.cy) / camera.fy, np.ones_like(ix)], -1)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def synthetic_frames(camera=None, n: int = 50, seed: int = 0) -> tuple[list[SimFrame], object]:
    """A camera sweeping inside a 6 x 4 x 3 m room with a box on the floor -> (frames, camera)."""
    camera = camera or nominal_camera()
    rng = np.random.default_rng(seed)
    rays = _pinhole_rays(camera).reshape(-1, 3)
    lo, hi = np.array([-3.0, -2.0, 0.0]), np.array([3.0, 2.0, 3.0])
    box_lo, box_hi = np.array([0.5, -0.4, 0.0]), np.array([1.3, 0.4, 0.8])
    frames = []
    for i in range(n):
        a = 2 * np.pi * i / n
        c = np.array([-1.0 * np.cos(a), -0.8 * np.sin(a), 1.2])
        yaw = a * 0.5
        # optical frame: z forward (towards +x world, rotated by yaw), x right, y down
        fwd = np.array([np.cos(yaw), np.sin(yaw), -0.2])
        fwd /= np.linalg.norm(fwd)
        right = np.cross(fwd, [0, 0, 1.0])
        right /= np.linalg.norm(right)
        down = np.cross(fwd, right)
        d_world = rays @ np.stack([right, down, fwd])          # (n, 3)
        with np.errstate(divide="ignore", invalid="ignore"):
            t_far = np.max([(hi - c) / d_world, (lo - c) / d_world], axis=0)
            room = np.min(np.where(t_far > 0, t_far, np.inf), axis=1)
            t1, t2 = (box_lo - c) / d_world, (box_hi - c) / d_world
            tn = np.max(np.minimum(t1, t2), axis=1)
            tf = np.min(np.maximum(t1, t2), axis=1)
        hit_box = (tn <= tf) & (tn > 0)
        r = np.where(hit_box, np.minimum(tn, room), room)
        r = r * (1 + 0.003 * rng.standard_normal(r.shape))
        valid = np.isfinite(r) & (r > 0.3) & (r < 8.0)
        depth = np.where(valid, np.round(np.nan_to_num(r) * 1000), 0).astype(np.uint16)
        amp = np.where(valid, np.clip(4000 / np.maximum(np.nan_to_num(r, nan=8.0), 0.3) ** 2, 1, 65535), 0)
        conf = np.where(valid, 0, 1).astype(np.uint8)
        hw = (camera.height, camera.width)
        frames.append(SimFrame(depth.reshape(hw), amp.astype(np.uint16).reshape(hw), conf.reshape(hw)))
    return frames, camera


def frames_from_session(path, limit: int | None = None) -> tuple[list[SimFrame], object]:
    """Load a scanmap session's frames (raw units) to serve them -> (frames, camera)."""
    from scanmap.session import open_session

    s = open_session(path)
    scale = s.camera.depth_scale
    out = []
    for f in s.iter_frames(range(min(len(s.frames), limit or len(s.frames)))):
        depth = np.where(np.isfinite(f.depth_m) & (f.depth_m > 0), np.round(f.depth_m / scale), 0)
        amp = f.amplitude if f.amplitude is not None else np.zeros(depth.shape, np.uint16)
        conf = f.confidence if f.confidence is not None else np.where(depth > 0, 0, 1).astype(np.uint8)
        out.append(SimFrame(depth.astype(np.uint16), amp.astype(np.uint16), conf.astype(np.uint8)))
    if not out:
        raise DeviceError(f"session {path} has no frames to serve")
    return out, s.camera


def fit_unprojection(camera) -> np.ndarray:
    """ifm intrinsic (model 0, pixel -> ray) coefficients fitted to the camera's OpenCV distortion.

    Returns (k1, k2, k5, k3, k4): the unprojection polynomial is linear in them given the distorted
    normalised coordinates and the undistorted target, so one least-squares solve does it.
    """
    if not any(camera.distortion):
        return np.zeros(5)
    import cv2

    iy, ix = np.mgrid[0:camera.height:4, 0:camera.width:4].astype(np.float64)
    uv = np.stack([ix.ravel(), iy.ravel()], -1)
    und = cv2.undistortPoints(uv.reshape(-1, 1, 2), camera.K, np.array(camera.distortion, float)).reshape(-1, 2)
    x = (uv[:, 0] - camera.cx) / camera.fx
    y = (uv[:, 1] - camera.cy) / camera.fy
    r2 = x * x + y * y
    A = np.zeros((2 * len(x), 5))
    A[0::2] = np.stack([x * r2, x * r2 ** 2, x * r2 ** 3, 2 * x * y, r2 + 2 * x * x], -1)
    A[1::2] = np.stack([y * r2, y * r2 ** 2, y * r2 ** 3, r2 + 2 * y * y, 2 * x * y], -1)
    b = np.empty(2 * len(x))
    b[0::2], b[1::2] = und[:, 0] - x, und[:, 1] - y
    return np.linalg.lstsq(A, b, rcond=None)[0]


def calibration_chunks(camera, header_version: int = 2) -> dict[int, bytes]:
    """O3D-style chunks 400/401/402 (16 float32 each for 401/402; mm and degrees)."""
    k1, k2, p1, p2, k3 = (list(camera.distortion) + [0.0] * 5)[:5]
    base = [camera.fx, camera.fy, camera.cx + 0.5, camera.cy + 0.5, 0.0]
    ext = [0.0] * 6
    u = fit_unprojection(camera)        # k1 k2 k5 k3 k4 in the O3D order
    intr = np.array(base + list(u) + ext, np.float32)
    inv = np.array(base + [k1, k2, k3, p1, p2] + ext, np.float32)
    return {
        400: C.encode_chunk(400, np.array(ext, np.float32), header_version=header_version),
        401: C.encode_chunk(401, intr, header_version=header_version),
        402: C.encode_chunk(402, inv, header_version=header_version),
    }


def chunk_types_from_schema(schema: dict) -> list[int]:
    out = []
    for el in schema.get("elements", []):
        if isinstance(el, dict) and el.get("type") == "blob":
            if el.get("id") not in BLOB_CHUNKS:
                raise ValueError(f"unknown blob id {el.get('id')!r}")
            out.append(BLOB_CHUNKS[el["id"]])
    return out


class PcicSimulator:
    """PCIC server thread on ``host:port`` (port 0 = pick a free one; see ``.port``)."""

    def __init__(self, frames: list[SimFrame], camera, *, fps: float = 25.0, host: str = "127.0.0.1",
                 port: int = 0, triggered: bool = False, header_version: int = 2,
                 disconnect_after: int | None = None, stall_after: int | None = None):
        if not frames:
            raise DeviceError("simulator needs at least one frame")
        self.frames, self.camera = frames, camera
        self.fps, self.triggered, self.header_version = fps, triggered, header_version
        self.disconnect_after, self.stall_after = disconnect_after, stall_after
        self._srv = socket.create_server((host, port))
        self._srv.settimeout(0.2)
        self.host, self.port = self._srv.getsockname()[:2]
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._calib = calibration_chunks(camera, header_version)
        self.frame_count = 0            # results sent (all connections)
        self.sent_indices: list[int] = []   # frame index of every result sent, in order
        self.connections = 0
        self._lock = threading.Lock()

    @property
    def address(self) -> str:
        return f"ifm://{self.host}:{self.port}"

    def start(self) -> "PcicSimulator":
        t = threading.Thread(target=self._accept_loop, name="pcic-sim-accept", daemon=True)
        t.start()
        self._threads.append(t)
        return self

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2)
        self._srv.close()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    # -- serving -----------------------------------------------------------------------------
    def result_content(self, index: int, types: list[int]) -> bytes:
        f = self.frames[index % len(self.frames)]
        ts = time.time_ns()
        with self._lock:
            fc = self.frame_count
        hv = self.header_version
        parts = []
        for t in types:
            if t in self._calib:
                parts.append(self._calib[t])
            elif t == 100:
                # a unit other than mm needs v3's DistanceResolution (as the O3R sends it)
                scale = float(self.camera.depth_scale)
                hv_d = hv if scale == 0.001 else max(hv, 3)
                meta = {"DistanceResolution": scale} if hv_d >= 3 else None
                parts.append(C.encode_chunk(100, f.depth_mm, header_version=hv_d, frame_count=fc, timestamp_ns=ts, meta=meta))
            elif t in (101, 103):
                parts.append(C.encode_chunk(t, f.amplitude, header_version=hv, frame_count=fc, timestamp_ns=ts))
            elif t == 300:
                parts.append(C.encode_chunk(300, f.confidence, header_version=hv, frame_count=fc, timestamp_ns=ts))
            elif t == 223:
                rays = _pinhole_rays(self.camera).astype(np.float32)
                parts.append(C.encode_chunk(223, rays, header_version=hv, frame_count=fc, timestamp_ns=ts))
        return C.encode_result(parts)

    def _accept_loop(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._srv.accept()
            except (socket.timeout, OSError):
                continue
            self.connections += 1
            t = threading.Thread(target=self._serve, args=(conn,), name="pcic-sim-conn", daemon=True)
            t.start()
            self._threads.append(t)

    def _serve(self, conn: socket.socket) -> None:
        state = {"output": True, "types": chunk_types_from_schema(DEFAULT_SCHEMA), "sent": 0}
        send_lock = threading.Lock()
        alive = threading.Event()
        alive.set()

        def send(data: bytes) -> None:
            with send_lock:
                conn.sendall(data)

        def send_result(index: int) -> None:
            content = self.result_content(index, state["types"])
            send(encode_frame(b"0000", content))
            with self._lock:
                self.frame_count += 1
                self.sent_indices.append(index % len(self.frames))
            state["sent"] += 1
            if self.disconnect_after is not None and state["sent"] >= self.disconnect_after:
                alive.clear()
                conn.shutdown(socket.SHUT_RDWR)
            if self.stall_after is not None and state["sent"] >= self.stall_after:
                while not self._stop.is_set() and alive.is_set():
                    time.sleep(0.05)

        def free_run() -> None:
            period = 1.0 / self.fps
            t_next = time.monotonic()
            i = 0
            while alive.is_set() and not self._stop.is_set():
                now = time.monotonic()
                if now < t_next:
                    time.sleep(min(t_next - now, 0.05))
                    continue
                t_next += period
                if t_next < now - 1.0:     # fell far behind (debugger, load): do not burst
                    t_next = now + period
                if state["output"]:
                    try:
                        send_result(i)
                    except OSError:
                        alive.clear()
                        break
                    i += 1

        conn.settimeout(0.2)
        runner = None
        if not self.triggered:
            runner = threading.Thread(target=free_run, name="pcic-sim-run", daemon=True)
            runner.start()
        buf = b""
        trig_index = 0
        try:
            while alive.is_set() and not self._stop.is_set():
                try:
                    data = conn.recv(65536)
                except socket.timeout:
                    continue
                if not data:
                    break
                buf += data
                while len(buf) >= 16:
                    try:
                        ticket, n = parse_header(buf[:16], MAX_FRAME)
                    except PcicError:
                        alive.clear()        # garbage from the client: drop it, as a device would
                        break
                    if len(buf) < 16 + n:
                        break
                    body, buf = buf[16:16 + n], buf[16 + n:]
                    cmd = bytes(split_frame(ticket, body))
                    reply = self._handle(cmd, state)
                    if reply == b"TRIGGER":
                        send(encode_frame(ticket, b"*"))
                        send_result(trig_index)
                        trig_index += 1
                    else:
                        send(encode_frame(ticket, reply))
        except (OSError, PcicError):
            pass
        finally:
            alive.clear()
            if runner:
                runner.join(timeout=1)
            conn.close()

    def _handle(self, cmd: bytes, state: dict) -> bytes:
        if len(cmd) == 2 and cmd[:1] == b"p" and cmd[1:] in b"0123456789ABCDEF" and cmd[1:]:
            mask = int(cmd[1:], 16)              # bit 0 results, 1 errors, 2 notifications
            state["output"] = bool(mask & 1)
            state["async_mask"] = mask
            return b"*"
        if cmd.startswith(b"c"):
            try:
                n = int(cmd[1:10])
                schema = json.loads(cmd[10:10 + n].decode())
                state["types"] = chunk_types_from_schema(schema)
            except (ValueError, UnicodeDecodeError, AttributeError):
                return b"!"
            return b"*"
        if cmd == b"t":
            return b"TRIGGER" if self.triggered else b"!"
        if cmd == b"V?":
            return b"03 01 04"
        if cmd.startswith(b"I") and cmd.endswith(b"?"):
            return self.result_content(max(self.frame_count - 1, 0), state["types"])
        return b"?"


def serve_main(argv=None) -> int:
    """``python -m devices.ifm.simulator [SESSION] --port P --fps F``: a standalone simulator process."""
    import argparse

    ap = argparse.ArgumentParser(description="PCIC camera simulator on loopback")
    ap.add_argument("session", nargs="?", help="scanmap session directory to serve (default: synthetic room)")
    ap.add_argument("--port", type=int, default=50010)
    ap.add_argument("--fps", type=float, default=25.0)
    ap.add_argument("--triggered", action="store_true")
    a = ap.parse_args(argv)
    frames, cam = frames_from_session(Path(a.session)) if a.session else synthetic_frames()
    sim = PcicSimulator(frames, cam, fps=a.fps, port=a.port, triggered=a.triggered).start()
    print(f"serving {len(frames)} frames on {sim.address}", flush=True)
    try:
        while True:
            time.sleep(1)
    except KeyboardInterrupt:
        sim.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(serve_main())
