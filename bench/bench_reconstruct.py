"""Whole reconstruction: wall and CPU time for 80 and 160 frames (352 x 264) and peak RSS for 400 frames.

Each reconstruction runs in its own process (`scanmap reconstruct`) so its peak RSS is measured
alone (resource.getrusage of the child). Sessions are simulated first (not timed).

    PYTHONPATH=. python bench/bench_reconstruct.py [--frames 80 160 400] [--work /tmp/scanmap-bench]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path


_CHILD = (
    "import resource, sys, json\n"
    "from scanmap.cli import main\n"
    "rc = main(sys.argv[1:])\n"
    "ru = resource.getrusage(resource.RUSAGE_SELF)\n"
    "print(json.dumps({'rc': rc, 'maxrss_kib': ru.ru_maxrss, 'cpu_s': ru.ru_utime + ru.ru_stime}))\n"
)


def _run(args: list[str]) -> tuple[float, float, float]:
    """(wall seconds, CPU seconds (user + sys, all threads), peak RSS GiB) of `scanmap ARGS` in a fresh
    process (its own getrusage)."""
    t = time.perf_counter()
    r = subprocess.run([sys.executable, "-c", _CHILD, *args], check=True, capture_output=True, text=True,
                       env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])})
    wall = time.perf_counter() - t
    info = json.loads(r.stdout.strip().splitlines()[-1])
    return wall, info["cpu_s"], info["maxrss_kib"] / 2 ** 20


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, nargs="+", default=[80, 160, 400])
    ap.add_argument("--work", default="/tmp/scanmap-bench")
    ap.add_argument("--seed", type=int, default=7)
    args = ap.parse_args()
    work = Path(args.work)
    py = sys.executable
    res: dict = {}
    for n in sorted(args.frames):
        sim = work / f"sim{n}"
        if not (sim / "session" / "session.json").is_file():
            subprocess.run([py, "-m", "scanmap", "simulate", str(sim), "--seed", str(args.seed), "--frames", str(n),
                            "--faults", "all", "--quiet"], check=True,
                           env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])})
        load = os.getloadavg()[0]
        wall, cpu, rss = _run(["reconstruct", str(sim / "session"), "-o", str(work / f"out{n}"), "--quiet"])
        rep = json.loads((work / f"out{n}" / "report.json").read_text())
        res[n] = {"wall_s": wall, "cpu_s": cpu, "pipeline_s": rep["timings_s"]["total"], "peak_rss_gib": rss,
                  "load_before": load, "load_after": os.getloadavg()[0], "stages_s": rep["timings_s"]}
        print(json.dumps({n: res[n]}), flush=True)
    if 80 in res and 160 in res:
        res["ratio_160_vs_80"] = res[160]["pipeline_s"] / res[80]["pipeline_s"]
        # the wall clock of a shared machine measures the neighbours too: CPU is the fair ratio
        res["cpu_ratio_160_vs_80"] = res[160]["cpu_s"] / res[80]["cpu_s"]
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
