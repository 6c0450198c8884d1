"""``scanmap demo``: reconstruct the bundled sample and score it against its ground truth."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

HELP = "reconstruct data_samples/sample and evaluate the result against its truth"


def _sample_dir() -> Path:
    return Path(__file__).resolve().parents[2] / "data_samples" / "sample"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("-o", "--out", default="scanmap-demo", help="output folder (default ./scanmap-demo)")
    parser.add_argument("--sample", help="sample folder with session/ and truth/ (default: data_samples/sample)")
    parser.add_argument("--config", help="TOML config for the reconstruction")
    parser.add_argument("--quiet", action="store_true", help="no progress on stderr")
    parser.add_argument("--no-baseline", action="store_true", help="do not score the tracker-only baseline beside the result")


def run(args: argparse.Namespace) -> int:
    from scanmap.errors import ScanmapError

    from scanmap.commands.reconstruct import _Progress, reconstruct_one
    from scanmap.config import load_config

    sample = Path(args.sample) if args.sample else _sample_dir()
    session, truth = sample / "session", sample / "truth"
    if not session.is_dir():
        raise ScanmapError(f"no sample session at {session} (regenerate it with `scanmap simulate {sample}`)")
    out = Path(args.out)
    summary = reconstruct_one(str(session), str(out), None if args.quiet else _Progress(sample.name, False),
                              cfg=load_config(args.config))
    print(f"reconstructed {summary['used']}/{summary['frames']} frames, {summary['map_points']} map points, "
          f"{summary['boxes']} boxes in {summary['seconds']:.1f} s -> {out}", file=sys.stderr)
    if not truth.is_dir():
        print(f"no truth at {truth}: skipped the evaluation", file=sys.stderr)
        return 0
    from devices.simulator.truth import load_truth
    from pipelines.evaluate import evaluate, evaluate_baseline, format_table, load_result

    truth_data = load_truth(truth)
    columns = {"result": evaluate(load_result(out), truth_data)}
    if not args.no_baseline:
        print("computing the tracker-only baseline ...", file=sys.stderr)
        columns["baseline"] = evaluate_baseline(truth_data, load_config(args.config).baseline)
    from pipelines.report_html import add_evaluation

    add_evaluation(out, columns)  # evaluation.json, and report.html again with the evaluation in it
    print(format_table(columns))
    print(f"report: {out / 'report.html'}", file=sys.stderr)
    return 0
