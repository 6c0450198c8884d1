"""``scanmap evaluate RESULT --truth TRUTH``: score a reconstruction (and the tracker-only baseline)."""
from __future__ import annotations

import argparse
import json
import sys

HELP = "score a result folder against a simulator truth, beside the tracker-only baseline"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("result", nargs="?", help="result folder (camera_poses.txt, map.ply, obstacles.json|sdf)")
    parser.add_argument("--truth", required=True, help="truth folder written by `scanmap simulate` (OUT/truth)")
    parser.add_argument("--json", metavar="FILE", help="write all figures as JSON to FILE ('-' = stdout)")
    parser.add_argument("--baseline-only", action="store_true", help="score only the tracker-only baseline")
    parser.add_argument("--no-baseline", action="store_true", help="do not compute the baseline")
    parser.add_argument("--save-baseline", metavar="DIR", help="also write the baseline as a result folder")
    parser.add_argument("--config", help="TOML config ([baseline] section)")


def run(args: argparse.Namespace) -> int:
    from scanmap.config import load_config
    from scanmap.errors import ScanmapError

    from devices.simulator.truth import load_truth
    from pipelines.evaluate import evaluate, evaluate_baseline, format_table, load_result

    if args.result is None and not args.baseline_only:
        raise ScanmapError("give a RESULT folder or --baseline-only")
    if args.baseline_only and args.no_baseline:
        raise ScanmapError("--baseline-only and --no-baseline exclude each other")
    cfg = load_config(args.config)
    truth = load_truth(args.truth)
    columns: dict[str, dict] = {}
    if args.result is not None and not args.baseline_only:
        columns["result"] = evaluate(load_result(args.result), truth)
    if not args.no_baseline:
        print("computing the tracker-only baseline ...", file=sys.stderr)
        columns["baseline"] = evaluate_baseline(truth, cfg.baseline, args.save_baseline)
    table = format_table(columns)
    doc = {"truth": str(truth.path), "seed": truth.meta.get("seed"),
           "faults": truth.meta.get("settings", {}).get("faults"), **columns}
    if "result" in columns:
        from pipelines.report_html import add_evaluation

        page = add_evaluation(args.result, doc)   # evaluation.json beside the result; the report shows it
        print(f"evaluation.json written to {args.result}" + (f"; {page} rebuilt" if page else ""), file=sys.stderr)
    if args.json == "-":
        print(json.dumps(doc, indent=2))
        print(table, file=sys.stderr)
    else:
        print(table)
        if args.json:
            with open(args.json, "w", encoding="utf-8") as f:
                json.dump(doc, f, indent=2)
    return 0
