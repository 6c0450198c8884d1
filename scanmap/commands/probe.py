"""``scanmap probe``: pivot-calibrate a tracked probe tip, pick probed points, build obstacles from them."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

HELP = "probe obstacles with a tracked tip: pivot calibration, probed points, boxes/planes/spheres/cylinders"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="probe_command", metavar="STEP", required=True)
    p = sub.add_parser("pivot", help="tip offset on the tracker from poses swung about a divot (sphere fit)")
    p.add_argument("poses", help="poses.csv recorded while the tip rests in a divot and the probe swings")
    p.add_argument("-o", "--output", required=True, help="TIP.json")
    p.add_argument("--config", help="TOML config ([probe] section)")
    p.set_defaults(_probe=_run_pivot)

    p = sub.add_parser("points", help="probed points: the tip's rests in a pose stream")
    p.add_argument("poses", help="poses.csv of the probing")
    p.add_argument("--tip", required=True, help="TIP.json from `scanmap probe pivot`")
    p.add_argument("-o", "--output", required=True, help="POINTS.csv (object,kind,x,y,z)")
    p.add_argument("--layout", nargs="+", metavar="NAME:KIND[:N]",
                   help="which consecutive rests belong to which obstacle, e.g. table:box wall:plane post:cylinder:8 "
                        "(box 4 points, plane 3, sphere 4, cylinder 6 by default); without it the kind column is "
                        "left empty for you to fill")
    p.add_argument("--config", help="TOML config ([probe] section)")
    p.set_defaults(_probe=_run_points)

    p = sub.add_parser("build", help="obstacles from POINTS.csv, exported like the reconstruction's")
    p.add_argument("points", help="POINTS.csv (object,kind,x,y,z in the tracking frame)")
    p.add_argument("-o", "--output", required=True, help="output folder")
    p.add_argument("--format", nargs="+", help="export formats (default: all the exporters know)")
    p.add_argument("--merge", help="obstacles.json of a scan (same tracking/map frame) to merge with")
    p.add_argument("--cal", help="CAL.json from `scanmap calibrate hand-eye`: export in the robot base frame")
    p.add_argument("--margin", type=float, help="m added on every side (default 0)")
    p.add_argument("--frame", default="map", help="frame name of the probed points (default map = tracking frame)")
    p.add_argument("--config", help="TOML config ([probe] section)")
    p.set_defaults(_probe=_run_build)


def run(args: argparse.Namespace) -> int:
    return args._probe(args)


def _read_stream(path):
    from scanmap.errors import ScanmapError
    from scanmap.session import read_poses_csv
    if not Path(path).is_file():
        raise ScanmapError(f"pose file {path} does not exist")
    s = read_poses_csv(path)
    ok = s.valid
    if ok.sum() == 0:
        raise ScanmapError(f"{path}: no valid pose")
    return s.t[ok], s.T_tracking_tracker[ok]


def _read_json(path, what):
    from scanmap.errors import ScanmapError
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise ScanmapError(f"cannot read {what} {path}: {exc}") from None


def _run_pivot(args) -> int:
    from scanmap.config import load_config

    from pipelines.calibration.pivot import pivot_calibration

    cfg = load_config(args.config).probe
    _, T = _read_stream(args.poses)
    res = pivot_calibration(T, cfg.min_spread_deg)
    Path(args.output).write_text(json.dumps(res.to_dict(), indent=1) + "\n")
    print(f"pivot: tip at {', '.join(f'{1e3 * v:.2f}' for v in res.p_tracker_tip)} mm on the tracker; "
          f"scatter {res.rms_mm:.3f} mm RMS ({res.max_mm:.3f} max) over {res.n_poses} poses turning "
          f"{res.spread_deg:.0f} deg; wrote {args.output}", file=sys.stderr)
    return 0


def _run_points(args) -> int:
    import numpy as np

    from scanmap.config import load_config
    from scanmap.errors import ScanmapError

    from pipelines.calibration.pivot import detect_rests, tip_positions
    from pipelines.calibration.probe import assign_layout, format_points_csv

    cfg = load_config(args.config).probe
    tip = _read_json(args.tip, "tip file")
    try:
        p_tip = np.asarray(tip["p_tracker_tip"], float).reshape(3)
    except (KeyError, ValueError, TypeError):
        raise ScanmapError(f"{args.tip}: no p_tracker_tip (write it with `scanmap probe pivot`)") from None
    t, T = _read_stream(args.poses)
    p = tip_positions(T, p_tip)
    rests = detect_rests(t, p, cfg.rest_min_s, cfg.rest_radius_mm * 1e-3)
    pts = np.array([np.median(p[a:b], axis=0) for a, b in rests]).reshape(-1, 3)
    if args.layout:
        groups = assign_layout(pts, args.layout)
        text = format_points_csv(groups)
    else:
        text = "object,kind,x,y,z\n" + "".join(f"p{i + 1},,{x:.6f},{y:.6f},{z:.6f}\n" for i, (x, y, z) in enumerate(pts))
    Path(args.output).write_text(text)
    print(f"{len(pts)} probed points (rests of >= {cfg.rest_min_s} s); wrote {args.output}", file=sys.stderr)
    return 0


def _run_build(args) -> int:
    import numpy as np

    from scanmap.config import load_config
    from scanmap.errors import ScanmapError
    from scanmap.obstacles import ObstacleScene, validate_scene

    from pipelines.calibration.probe import build_scene, parse_points_csv, transform_scene
    from pipelines.export import write_exports

    cfg = load_config(args.config, {"probe": {"margin": args.margin} if args.margin is not None else {}}).probe
    try:
        text = Path(args.points).read_text()
    except OSError as exc:
        raise ScanmapError(f"cannot read {args.points}: {exc.strerror}") from None
    groups = parse_points_csv(text, args.points)
    scene = build_scene(groups, args.frame, cfg.margin)
    n_probed = len(groups)
    if args.merge:
        scanned = ObstacleScene.from_dict(_read_json(args.merge, "obstacles"))
        if scanned.frame != scene.frame:
            raise ScanmapError(f"{args.merge} is in frame {scanned.frame!r}, the probed points in {scene.frame!r} "
                               "(use --frame)")
        scene = scanned.merged(scene)
    if args.cal:
        cal = _read_json(args.cal, "calibration")
        try:
            T_base_vr = np.asarray(cal["T_base_vr"], float).reshape(4, 4)
        except (KeyError, ValueError, TypeError):
            raise ScanmapError(f"{args.cal}: no T_base_vr (write it with `scanmap calibrate hand-eye`)") from None
        scene = transform_scene(scene, T_base_vr, "robot_base")
    validate_scene(scene)
    written = write_exports(scene, args.output, args.format)
    print(f"{n_probed} probed obstacles" + (f" merged with {args.merge}" if args.merge else "") +
          f" in frame {scene.frame}; wrote " + ", ".join(str(p) for p in written.values()), file=sys.stderr)
    return 0
