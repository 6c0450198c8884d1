"""``scanmap stitch SESSION -o OUT``: amplitude panoramas and image-based relative motion vs the tracker."""
from __future__ import annotations

import argparse
import json
import sys

HELP = "stitch amplitude images into panoramas; check homography motions against the tracker"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("session", help="session directory (or a TUM / Redwood folder with amplitude)")
    parser.add_argument("-o", "--output", required=True, help="output folder (panoramas/, stitching.json)")
    parser.add_argument("-c", "--config", help="TOML config file; its [stitch] section is used")
    parser.add_argument("--binning", choices=["view", "coordinate"], help="pose binning rule")
    parser.add_argument("--min-overlap", type=float, help="view binning: predicted overlap with the group's first frame")
    parser.add_argument("--axis", choices=["x", "y", "z", "yaw"], help="coordinate binning: the coordinate")
    parser.add_argument("--tolerance", type=float, help="coordinate binning: tolerance (m, or rad for yaw)")
    parser.add_argument("--max-group-size", type=int, help="frames per group at most")
    parser.add_argument("--frame-step", type=int, help="use every n-th frame")
    parser.add_argument("--method", choices=["magsac", "ransac", "usac_accurate", "usac_default", "lmeds"],
                        help="robust homography estimator")
    parser.add_argument("--no-merge", action="store_true", help="do not merge group panoramas")
    parser.add_argument("--json", action="store_true", help="print the consistency summary as JSON on stdout")


def run(args: argparse.Namespace) -> int:
    from scanmap.config import load_config
    from scanmap.session import open_session

    from pipelines.stitching.run import run_stitching, write_outputs

    over = {k: v for k, v in {
        "binning": args.binning, "min_overlap": args.min_overlap, "bin_axis": args.axis,
        "bin_tolerance": args.tolerance, "max_group_size": args.max_group_size, "frame_step": args.frame_step,
        "method": args.method}.items() if v is not None}
    if args.no_merge:
        over["merge_groups"] = False
    cfg = load_config(args.config, {"stitch": over} if over else None).stitch
    session = open_session(args.session)
    res = run_stitching(session, cfg)
    js = write_outputs(res, args.output)
    summ = res.consistency_summary()
    n_pano = sum(len(g.panoramas) for g in res.groups)
    print(f"{len(res.groups)} groups, {len(res.pairs)} pairs stitched, {len(res.rejected)} rejected, "
          f"{n_pano} panoramas, {len(res.merged)} merged; {summ['flagged']} of {summ['pairs']} pairs "
          f"disagree with the tracker -> {js}", file=sys.stderr)
    if args.json:
        print(json.dumps(summ, indent=2))
    return 0
