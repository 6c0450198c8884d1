"""``scanmap record``: record a live session from a ToF camera and a tracker."""
from __future__ import annotations

import argparse
import sys

HELP = "record a session live from an ifm camera (or the loopback simulator) and a tracker"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--camera", required=True,
                        help="ifm://HOST[:PCIC_PORT], or sim / sim://SESSION_DIR (PCIC simulator on loopback)")
    parser.add_argument("--tracker", help="serial://PORT?baud=115200&format=diy|csv, openvr[://SERIAL], "
                                          "sim[://SEED][?rate=250], usb[://SERIAL], "
                                          "pcap://CAPTURE.pcap.gz[?pace=0&calibration=FILE.json]; omit to record frames only")
    parser.add_argument("--reference", metavar="SERIAL",
                        help="also record a static reference tracker fixed in the cell (poses_reference.csv): its "
                             "serial (OpenVR, usb, pcap device=), DIY object number (serial), or any name (sim)")
    parser.add_argument("-o", "--output", required=True, help="session directory to create")
    g = parser.add_mutually_exclusive_group()
    g.add_argument("--frames", type=int, help="stop after N frames")
    g.add_argument("--duration", type=float, help="stop after S seconds")
    parser.add_argument("--T-tracker-camera", dest="T_tracker_camera",
                        help="file with the 4x4 T_tracker_camera (JSON list, or 4 lines of 4 numbers)")
    parser.add_argument("--triggered", action="store_true", help="software-trigger every frame instead of free-running")
    parser.add_argument("--timeout", type=float, default=2.0, help="PCIC read timeout in seconds (default 2)")
    x = parser.add_argument_group("camera configuration over XML-RPC (ifm:// only; skipped with a warning if unreachable)")
    x.add_argument("--xmlrpc-port", type=int, default=80)
    x.add_argument("--no-xmlrpc", action="store_true", help="do not touch the camera configuration")
    x.add_argument("--frame-rate", type=float, help="frames per second")
    x.add_argument("--exposure", type=int, help="exposure time in microseconds")
    x.add_argument("--imager-mode", help="imager type, e.g. under5m_moderate, upto30m_moderate")
    x.add_argument("--resolution", choices=["23k", "100k"], help="imager resolution (100k = 352x264)")
    s = parser.add_argument_group("simulator (--camera sim)")
    s.add_argument("--sim-fps", type=float, default=25.0)
    s.add_argument("--sim-frames", type=int, default=300, help="frames of sim://SESSION_DIR to load and loop (default 300)")


def load_T(path: str):
    import json

    import numpy as np

    from scanmap.errors import ScanmapError

    try:
        text = open(path, encoding="utf-8").read()
    except OSError as e:
        raise ScanmapError(f"cannot read --T-tracker-camera {path}: {e.strerror}") from None
    try:
        v = json.loads(text)
        if isinstance(v, dict):
            v = v.get("T_tracker_camera", v.get("T"))
        T = np.asarray(v, float)
    except (ValueError, TypeError):
        try:
            T = np.loadtxt(path, dtype=float)
        except ValueError:
            raise ScanmapError(f"--T-tracker-camera {path}: not a JSON 4x4 list or a 4x4 text matrix") from None
    if T.shape != (4, 4) or not np.all(np.isfinite(T)) or not np.allclose(T[3], [0, 0, 0, 1]):
        raise ScanmapError(f"--T-tracker-camera {path}: expected a finite 4x4 rigid transform, got shape {T.shape}")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-4):
        raise ScanmapError(f"--T-tracker-camera {path}: rotation part is not orthonormal")
    return T


class _StatusPrinter:
    def __init__(self, stream=None):
        self.stream = stream or sys.stderr      # looked up now: tests and callers swap sys.stderr
        self.tty = self.stream.isatty()
        self.n = 0

    def __call__(self, status) -> None:
        self.n += 1
        if self.tty:
            self.stream.write("\r\x1b[K" + status.line())
            self.stream.flush()
        elif self.n % 5 == 1 or status.warnings:
            self.stream.write(status.line() + "\n")
            self.stream.flush()

    def end(self) -> None:
        if self.tty and self.n:
            self.stream.write("\n")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from devices.cameras import CameraOptions, open_camera
    from devices.recorder import Recorder
    from devices.trackers.registry import open_pose_source, open_reference_source
    from scanmap.errors import ScanmapError, warn

    T = load_T(args.T_tracker_camera) if args.T_tracker_camera else None
    if args.frames is not None and args.frames < 1:
        raise ScanmapError(f"--frames must be >= 1, got {args.frames}")
    if args.duration is not None and args.duration <= 0:
        raise ScanmapError(f"--duration must be > 0, got {args.duration}")
    out = Path(args.output)
    if (out / "frames.csv").exists():
        raise ScanmapError(f"{out} already holds a session; choose another output folder")
    tracker = open_pose_source(args.tracker) if args.tracker else None
    if tracker is None:
        warn("no --tracker: recording frames without poses")
    reference_source = None
    if args.reference:
        if tracker is None:
            raise ScanmapError("--reference needs --tracker (the reference is read through the same tracking system)")
        if not tracker.set_reference(args.reference):
            reference_source = open_reference_source(args.tracker, args.reference)
    opened = open_camera(args.camera, CameraOptions(
        timeout=args.timeout, triggered=args.triggered, xmlrpc=not args.no_xmlrpc, xmlrpc_port=args.xmlrpc_port,
        frame_rate=args.frame_rate, exposure_us=args.exposure, imager_mode=args.imager_mode,
        resolution=args.resolution, sim_fps=args.sim_fps, sim_frames=args.sim_frames))
    printer = _StatusPrinter()
    rec = Recorder(opened.camera, out, tracker, frames=args.frames, duration=args.duration, T_tracker_camera=T,
                   status=printer, camera_info=opened.info, fallback_camera=opened.fallback_model,
                   reference=args.reference, reference_source=reference_source)
    try:
        summary = rec.run()
    finally:
        printer.end()
        opened.close()
    sys.stderr.write(f"recorded {summary.frames} frames and {summary.poses} poses in {summary.duration_s:.1f} s "
                     f"to {summary.path}; dropped {summary.dropped_frames}; gaps {len(summary.gaps)}"
                     + (" (interrupted)" if summary.interrupted else "") + "\n")
    return 0
