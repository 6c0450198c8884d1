"""``scanmap simulate OUT``: a simulated tracked ToF scan of a random robot cell, with its ground truth."""
from __future__ import annotations

import argparse
import sys

HELP = "simulate a tracked ToF scan of a robot cell: writes OUT/session and OUT/truth"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("out", help="output folder (gets session/ and truth/)")
    parser.add_argument("--seed", type=int, help="scene, path and faults (default 0)")
    parser.add_argument("--frames", type=int, help="camera frames at 5 Hz (default 80)")
    parser.add_argument("--faults", choices=("none", "jumps", "all"),
                        help="tracker faults: none (jitter only), jumps, all (jumps, frozen, loss + switching bias; default)")
    parser.add_argument("--config", help="TOML config; its [simulator] section gives defaults")
    parser.add_argument("--scene", choices=("classic", "clutter", "mixed"),
                        help="scene family: classic (a table, a pedestal, upright boxes, a square fence; default), "
                             "clutter (shelves, chairs, desks with monitors, pipes, cables, tipped crates, guards, "
                             "items against a fence that need not be square or closed), mixed (one of them per seed)")
    parser.add_argument("--obstacles", type=int, help="obstacles 4..8 besides the fence (default: random per seed); "
                                                      "clutter: 3..15 groups")
    parser.add_argument("--jitter-mm", type=float, help="tracker jitter (default: random per seed, 0.1-0.8 mm)")
    parser.add_argument("--hand-eye-error-mm", type=float,
                        help="perturb the T_tracker_camera written to session.json (the truth keeps the true one)")
    parser.add_argument("--hand-eye-error-deg", type=float, help="rotation part of that perturbation")
    parser.add_argument("--static", action="store_true", default=None, help="camera held still for the whole recording")
    parser.add_argument("--motion", choices=("walk", "calibration"),
                        help="walk: hand-held walk round the cell (default); calibration: the camera waved about "
                             "three axes in front of the cell, for `scanmap calibrate camera-tracker`")
    parser.add_argument("--latency-ms", type=float,
                        help="frame timestamps lag the exposure by this much (a camera-tracker time offset)")
    parser.add_argument("--exposure-change", type=float, metavar="FACTOR",
                        help="the camera changes its exposure now and then, by up to FACTOR (1..4) between "
                             "the darkest and the brightest frame (default 1: constant)")
    parser.add_argument("--close-passes", type=int, metavar="N",
                        help="N times the camera leans in to 0.35-0.6 m of what it looks at (default 0)")
    parser.add_argument("--speed", type=float, nargs=2, metavar=("MIN", "MAX"), help="walking speed range in m/s")
    parser.add_argument("--robot", action="store_true", default=None,
                        help="a robot arm in the cell (truth/robot_*: its URDF, joints and base as a calibration)")
    parser.add_argument("--reference", action="store_true", default=None,
                        help="a static reference tracker in the cell (session/poses_reference.csv): it sees the "
                             "same base-station re-solves as the camera's tracker, plus its own jitter and jumps")
    parser.add_argument("--reference-moves-mm", type=float, metavar="MM",
                        help="bad input: the reference is pushed by MM during the recording")
    parser.add_argument("--resolve-seed", type=int, metavar="N",
                        help="the base stations were re-solved since recording --seed: the same cell, path and "
                             "reference in another tracking frame, with other faults (truth.json T_tracking_world)")
    parser.add_argument("--quiet", action="store_true", help="no progress on stderr")


def run(args: argparse.Namespace) -> int:
    from scanmap.config import load_config

    from devices.simulator.scan import simulate

    given = {k: getattr(args, k) for k in ("seed", "frames", "faults", "static", "motion", "hand_eye_error_mm",
                                           "hand_eye_error_deg", "latency_ms", "obstacles", "jitter_mm",
                                           "exposure_change", "close_passes", "robot", "reference",
                                           "reference_moves_mm", "resolve_seed", "scene")}
    sim: dict = {k: v for k, v in given.items() if v is not None}
    if sim.get("reference_moves_mm"):
        sim["reference"] = True
    if args.speed:
        sim["speed_min"], sim["speed_max"] = args.speed
    cfg = load_config(args.config, {"simulator": sim}).simulator

    def progress(i: int, n: int) -> None:
        if not args.quiet and (i == n or i % 20 == 0):
            print(f"simulating frame {i}/{n}", file=sys.stderr, flush=True)

    res = simulate(args.out, cfg, progress=progress)
    print(f"wrote {res.session} ({res.frames} frames, {res.tracker_samples} tracker samples, "
          f"{100 * res.valid_pixel_share:.0f}% valid pixels) and {res.truth} "
          f"({res.surface_samples} surface samples) in {res.seconds:.1f} s", file=sys.stderr)
    return 0
