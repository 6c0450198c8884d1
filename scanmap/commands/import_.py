"""``scanmap import SRC -o SESSION``: convert a TUM or Redwood folder into a scanmap session."""
from __future__ import annotations

import argparse

HELP = "convert a TUM RGB-D or Redwood folder into a scanmap session"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("source", help="TUM or Redwood folder")
    parser.add_argument("-o", "--output", required=True, help="new session directory")
    parser.add_argument("--intrinsics", help="JSON with fx fy cx cy (TUM folders without camera.json)")


def run(args: argparse.Namespace) -> int:
    import sys
    from dataclasses import replace

    import numpy as np

    from scanmap.commands.info import load_source
    from scanmap.session import SessionWriter

    src = load_source(args.source, args.intrinsics)
    # stored depth keeps the source's units; record them in depth_scale
    camera = replace(src.camera, depth_scale=src.depth_scale)
    with SessionWriter(args.output, camera, src.T_tracker_camera, src.tracking_frame,
                       devices={"import": {"source": str(src.path), "kind": src.kind}}) as w:
        w.add_poses(src.poses.t, src.poses.T_tracking_tracker, src.poses.valid)
        n = 0
        for frame in src.iter_frames():
            raw = np.round(frame.depth_m / src.depth_scale).astype(np.uint16)
            w.add_frame(frame.t, raw, frame.amplitude, frame.confidence)
            n += 1
    print(f"wrote {n} frames and {len(src.poses)} poses to {args.output}", file=sys.stderr)
    return 0
