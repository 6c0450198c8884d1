"""``scanmap calibrate``: hand-eye / robot-cell frame, sample stations, camera on the tracker."""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

HELP = "calibrate: hand-eye and robot-cell frame, sample stations for a robot program, camera on the tracker"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="calibrate_command", metavar="WHAT", required=True)

    p = sub.add_parser("hand-eye", help="X = T_tool_tracker and Y = T_base_vr from robot and tracker poses at stations")
    p.add_argument("samples", help="CSV: station,robot_tx..robot_qw,tracker_tx..tracker_qw (metres)")
    p.add_argument("-o", "--output", required=True, help="CAL.json")
    p.add_argument("--config", help="TOML config ([hand_eye] section)")
    p.add_argument("--closed-form", help="closed form: best (default), shah, li, park, tsai, horaud, andreff, daniilidis")
    p.add_argument("--no-robust", action="store_true", help="plain least squares, keep every station")
    p.add_argument("--sigma-mm", type=float, help="tracker noise per reading (default 0.3)")
    p.add_argument("--sigma-deg", type=float, help="tracker rotation noise per reading (default 0.05)")
    p.set_defaults(_calibrate=_run_hand_eye)

    p = sub.add_parser("stations", help="robot poses in a spherical volume element for a hand-eye robot program")
    p.add_argument("-o", "--output", required=True, help="stations CSV (station,tx,ty,tz,qx,qy,qz,qw,rz,ry,rx)")
    p.add_argument("-n", "--count", type=int, help="number of stations (default 20)")
    p.add_argument("--center", type=float, nargs=3, metavar=("X", "Y", "Z"), help="sphere centre in the base frame (m)")
    p.add_argument("--radius", type=float, nargs=2, metavar=("MIN", "MAX"), help="m (default 0.55 0.7)")
    p.add_argument("--azimuth", type=float, nargs=2, metavar=("MIN", "MAX"), help="deg about base z from +x (default -45 45)")
    p.add_argument("--elevation", type=float, nargs=2, metavar=("MIN", "MAX"), help="deg above the xy plane (default 20 60)")
    p.add_argument("--tilt", type=float, help="largest tilt of the tool z away from the centre, deg (default 25)")
    p.add_argument("--roll", type=float, help="largest roll about the tool z, deg (default 90)")
    p.add_argument("--seed", type=int)
    p.add_argument("--config", help="TOML config ([stations] section)")
    p.set_defaults(_calibrate=_run_stations)

    p = sub.add_parser("camera-tracker", help="T_tracker_camera from a static-scene recording (ICP vs tracker motion)")
    p.add_argument("session", help="session folder of a static scene scanned with a moving camera")
    p.add_argument("-o", "--output", required=True, help="T.json")
    p.add_argument("--config", help="TOML config ([camera_tracker] section)")
    p.add_argument("--frame-step", type=int, help="use every n-th frame")
    p.add_argument("--pair-gap", type=int, help="frames between the two frames of a motion pair")
    p.add_argument("--bootstrap", type=int, help="resamples for the uncertainty (0 = none)")
    p.set_defaults(_calibrate=_run_camera_tracker)


def run(args: argparse.Namespace) -> int:
    return args._calibrate(args)


def _write_json(path: str, data: dict) -> None:
    from scanmap.errors import ScanmapError
    try:
        Path(path).write_text(json.dumps(data, indent=1) + "\n")
    except OSError as exc:
        raise ScanmapError(f"cannot write {path}: {exc.strerror}") from None


def _run_hand_eye(args) -> int:
    from scanmap.config import load_config
    from scanmap.errors import ScanmapError

    from pipelines.calibration import handeye

    ov = {k: v for k, v in (("closed_form", args.closed_form), ("sigma_mm", args.sigma_mm),
                            ("sigma_deg", args.sigma_deg)) if v is not None}
    if args.no_robust:
        ov["robust"] = False
    cfg = load_config(args.config, {"hand_eye": ov}).hand_eye
    try:
        text = Path(args.samples).read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise ScanmapError(f"cannot read {args.samples}: {exc}") from None
    samples = handeye.parse_samples_csv(text, args.samples)
    stations = handeye.average_stations(samples, cfg.reading_reject_mm)
    res = handeye.calibrate(stations, cfg)
    out = res.to_dict()
    _write_json(args.output, out)
    print(f"hand-eye: {len(res.station)} stations ({len(samples.station)} readings), closed form "
          f"{res.closed_form_method}, residual {out['residual_mm']:.3f} mm / {out['residual_deg']:.4f} deg RMS",
          file=sys.stderr)
    print(f"{'station':>10} {'mm':>8} {'deg':>8} {'readings':>8} {'spread mm':>9}", file=sys.stderr)
    for s in out["per_station"]:
        print(f"{s['station']:>10} {s['residual_mm']:8.3f} {s['residual_deg']:8.4f} {s['n_readings']:8d} "
              f"{s['reading_spread_mm']:9.3f}{'  OUTLIER' if s['outlier'] else ''}", file=sys.stderr)
    for n in res.notes:
        print(f"note: {n}", file=sys.stderr)
    print(f"wrote {args.output}", file=sys.stderr)
    return 0


def _run_stations(args) -> int:
    from scanmap.config import load_config
    from scanmap.errors import ScanmapError

    from pipelines.calibration.stations import format_stations_csv, generate_stations

    ov = {k: v for k, v in (("count", args.count), ("center", args.center), ("radius", args.radius),
                            ("azimuth_deg", args.azimuth), ("elevation_deg", args.elevation),
                            ("tilt_deg", args.tilt), ("roll_deg", args.roll), ("seed", args.seed)) if v is not None}
    c = load_config(args.config, {"stations": ov}).stations
    T = generate_stations(c.count, c.center, c.radius, c.azimuth_deg, c.elevation_deg, c.tilt_deg, c.roll_deg, c.seed)
    try:
        Path(args.output).write_text(format_stations_csv(T))
    except OSError as exc:
        raise ScanmapError(f"cannot write {args.output}: {exc.strerror}") from None
    print(f"wrote {c.count} stations to {args.output}", file=sys.stderr)
    return 0


def _run_camera_tracker(args) -> int:
    from scanmap.config import load_config
    from scanmap.session import open_session

    from pipelines.calibration.camera_tracker import calibrate_camera_tracker

    ov = {k: v for k, v in (("frame_step", args.frame_step), ("pair_gap", args.pair_gap),
                            ("bootstrap", args.bootstrap)) if v is not None}
    config = load_config(args.config, {"camera_tracker": ov})
    cfg = config.camera_tracker
    session = open_session(args.session)

    def progress(i, n):
        if i == n or i % 10 == 0:
            print(f"ICP pair {i}/{n}", file=sys.stderr, flush=True)

    res = calibrate_camera_tracker(session, cfg, progress=progress, cloud_cfg=config.clouds)
    out = res.to_dict()
    _write_json(args.output, out)
    u = out["uncertainty"]
    print(f"camera-tracker: {out['pairs_used']} motion pairs; change from the stored T_tracker_camera "
          f"{out['change_from_stored_mm']:.2f} mm / {out['change_from_stored_deg']:.3f} deg; "
          f"1-sigma {u['translation_mm']:.2f} mm / {u['rotation_deg']:.3f} deg", file=sys.stderr)
    imp = out.get("improvement") or {}
    if imp:
        print(f"map consistency (point-to-plane between frames, median): stored {imp['stored_mm']:.2f} mm -> "
              f"estimated {imp['estimated_mm']:.2f} mm", file=sys.stderr)
    print(f"wrote {args.output}", file=sys.stderr)
    return 0
