"""``scanmap info SESSION``: validate and summarise a session or an imported folder."""
from __future__ import annotations

import argparse
import json

HELP = "validate and summarise a session (or a TUM / Redwood folder); exit 0 if usable"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("session", help="session directory, or a TUM / Redwood folder")
    parser.add_argument("--intrinsics", help="JSON with fx fy cx cy (for TUM folders without camera.json)")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")


def load_source(path: str, intrinsics: str | None = None):
    """Open a session or an imported folder, with intrinsics given on the command line if any."""
    from pathlib import Path

    from scanmap.session import open_session

    camera = None
    if intrinsics:
        from scanmap.importers import load_intrinsics_json

        camera = load_intrinsics_json(Path(intrinsics), depth="z", depth_scale=1 / 5000.0)
    return open_session(path, camera)


def run(args: argparse.Namespace) -> int:
    from pipelines.poses import analyse_stream
    from scanmap.config import PosesConfig
    from scanmap.errors import SessionError
    from scanmap.summary import StreamEvent, summarize

    session = load_source(args.session, args.intrinsics)
    events = []
    if len(session.poses) >= 3:
        found = analyse_stream(session.poses, PosesConfig())[1]
        events = [StreamEvent(e.kind, e.t_start, e.t_end, e.magnitude_m) for e in found]
    summary = summarize(session, events)
    if args.json:
        print(json.dumps(summary.to_dict(), indent=2))
    else:
        print("\n".join(summary.lines()))
    if summary.frames_with_pose == 0:
        raise SessionError(f"{args.session}: no frame has a tracker pose (poses.csv empty or all invalid)")
    return 0
