"""``scanmap demo``: reconstruct the bundled sample and score it against its ground truth."""
from __future__ import annotations

import argparse
import json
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


def run(args: argparse.Namespace) -> int:
    from scanmap.errors import ScanmapError

    from scanmap.commands.reconstruct import reconstruct_one

    sample = Path(args.sample) if args.sample else _sample_dir()
    session, truth = sample / "session", sample / "truth"
    if not session.is_dir():
        raise ScanmapError(f"no sample session at {session} (regenerate it with `scanmap simulate {sample}`)")
    out = Path(args.out)
    summary = reconstruct_one(str(session), str(out), args.config, {}, args.quiet)
    print(f"reconstructed {summary['used']}/{summary['frames']} frames, {summary['map_points']} map points, "
          f"{summary['boxes']} boxes in {summary['seconds']:.1f} s -> {out}", file=sys.stderr)
    if not truth.is_dir():
        print(f"no truth at {truth}: skipped the evaluation", file=sys.stderr)
        return 0
    try:
        from pipelines import evaluate as ev
    except ImportError:
        raise ScanmapError("pipelines.evaluate is not installed; cannot score the demo") from None
    from devices.simulator.truth import load_truth

    scores = ev.evaluate(ev.load_result(out), load_truth(truth))
    (out / "evaluation.json").write_text(json.dumps(scores, indent=1, default=float) + "\n")
    table = ev.format_table({"result": scores}) if hasattr(ev, "format_table") else json.dumps(scores, indent=1)
    print(table)
    return 0
