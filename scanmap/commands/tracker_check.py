"""``scanmap tracker-check POSES.csv -o DIR``: is the tracker fit for a scan?"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

HELP = ("tracker diagnostics from a pose stream: drift, settling, noise, jumps, frozen stretches, and a verdict "
        "(exit 0 fit for a scan, 1 not fit)")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("poses", help="poses.csv (a session's layout) or a session folder")
    parser.add_argument("-o", "--output", required=True, help="output folder (tracker_check.json, PNG plots)")
    parser.add_argument("--motion", choices=("static", "linear"), default="static",
                        help="the tracker rested (static, default) or moved along a straight line (linear)")
    parser.add_argument("--nominal-length", type=float, metavar="M", help="linear: the commanded travel in metres")
    parser.add_argument("--config", help="TOML config ([tracker_check] section)")
    parser.add_argument("--jump-mm", type=float, help="smallest step reported (default 3; rises with noise)")
    parser.add_argument("--reference", metavar="POSES.csv",
                        help="a static reference tracker's stream (default: the session's poses_reference.csv): "
                             "its stability and the noise of the pose relative to it")
    parser.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    parser.add_argument("--json", action="store_true", help="also print the JSON to stdout")


def run(args: argparse.Namespace) -> int:
    from scanmap.config import load_config
    from scanmap.errors import ScanmapError
    from scanmap.session import read_poses_csv

    from pipelines.tracker_check import check_poses, format_summary, plot_report

    ov = {"jump_mm": args.jump_mm} if args.jump_mm is not None else {}
    cfg = load_config(args.config, {"tracker_check": ov}).tracker_check
    src = Path(args.poses)
    if src.is_dir():
        src = src / "poses.csv"
    if not src.is_file():
        raise ScanmapError(f"pose file {src} does not exist")
    stream = read_poses_csv(src)
    rep = check_poses(stream.t, stream.T_tracking_tracker, stream.valid, cfg, args.motion, args.nominal_length)
    reference = _check_reference(args, src, stream, cfg)
    out = Path(args.output)
    try:
        out.mkdir(parents=True, exist_ok=True)
        data = rep.to_dict()
        data["source"] = str(src)
        if reference is not None:
            data["reference"] = {k: v for k, v in reference.items() if k != "summary"}
        (out / "tracker_check.json").write_text(json.dumps(data, indent=1) + "\n")
        if not args.no_plots:
            for name, fig in plot_report(rep).items():
                fig.savefig(out / f"{name}.png", dpi=100)
    except OSError as exc:
        raise ScanmapError(f"cannot write to {out}: {exc.strerror}") from None
    print(format_summary(rep), file=sys.stderr)
    if reference is not None:
        from pipelines.tracker_check import format_reference_summary

        print(format_reference_summary(reference), file=sys.stderr)
    print(f"wrote {out / 'tracker_check.json'}" + ("" if args.no_plots else " and PNG plots"), file=sys.stderr)
    if args.json:
        print(json.dumps(data, indent=1))
    return 0 if rep.fit_for_scan else 1


def _check_reference(args: argparse.Namespace, src: Path, stream, cfg):
    """check_reference's result for --reference or the session's poses_reference.csv, else None."""
    from scanmap.config import load_config
    from scanmap.errors import ScanmapError
    from scanmap.session import REFERENCE_POSES, read_poses_csv

    from pipelines.tracker_check import check_reference

    path = Path(args.reference) if args.reference else src.parent / REFERENCE_POSES
    if not path.is_file():
        if args.reference:
            raise ScanmapError(f"reference pose file {path} does not exist")
        return None
    return check_reference(read_poses_csv(path), stream, cfg, load_config(args.config).reference, args.motion)
