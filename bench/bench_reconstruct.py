"""Whole reconstruction: wall and CPU time for 80 and 160 frames (352 x 264) and peak RSS for 400 frames.

Each reconstruction runs in its own process (`scanmap reconstruct`) so its peak RSS is measured
alone (resource.getrusage of the child). Sessions are simulated first (not timed).
``--tum-frames N`` adds a 640 x 480 session of N frames (the issue's memory target: 400 frames below
4 GB peak): the real TUM slice played forward, backward, forward... (the simulator makes 352 x 264 only).

    PYTHONPATH=. python bench/bench_reconstruct.py [--frames 80 160 400] [--tum-frames 400] [--work /tmp/scanmap-bench]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import shutil
import time
from pathlib import Path

import numpy as np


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


def _mirrored(t: np.ndarray, t0: float, t1: float, seg: int, span: float) -> np.ndarray:
    """Times t of the slice [t0, t1] as segment seg of the repeated session: even segments forward,
    odd ones backward (so the trajectory and the scene stay continuous from one to the next)."""
    return t0 + seg * span + ((t - t0) if seg % 2 == 0 else (t1 - t))


def _tum_session(work: Path, tum: Path, n: int) -> Path:
    """A TUM-layout session of n 640 x 480 frames from the slice in ``tum``: its depth maps, grey images and
    mocap poses repeated forward and backward with continuing time stamps. Each repetition's files
    are links of their own name, so no cache can take a repeated frame for one it has read."""
    out = work / f"tum{n}"
    if (out / "depth.txt").is_file():
        return out
    rows = {name: [r.split() for r in (tum / f"{name}.txt").read_text().splitlines() if r and not r.startswith("#")]
            for name in ("depth", "gray", "groundtruth")}
    t_depth = np.array([float(r[0]) for r in rows["depth"]])
    t0, t1 = t_depth[0], t_depth[-1]
    span = t1 - t0 + float(np.median(np.diff(t_depth)))
    seg_count = -(-n // len(t_depth))
    listing = {"depth": [], "gray": [], "groundtruth": []}
    for seg in range(seg_count):
        for name in ("depth", "gray"):
            (out / name).mkdir(parents=True, exist_ok=True)
            for r in rows[name]:
                link = out / name / f"s{seg}_{Path(r[1]).name}"
                if not link.exists():
                    link.symlink_to((tum / r[1]).resolve())
                t = _mirrored(np.array([float(r[0])]), t0, t1, seg, span)[0]
                listing[name].append((t, f"{name}/{link.name}"))
        gt = np.array([[float(c) for c in r[:8]] for r in rows["groundtruth"]])
        gt = gt[(gt[:, 0] >= t0) & (gt[:, 0] <= t1) | ((gt[:, 0] < t0) & (seg == 0))
                | ((gt[:, 0] > t1) & (seg == seg_count - 1))]
        gt[:, 0] = _mirrored(gt[:, 0], t0, t1, seg, span)
        listing["groundtruth"] += [(row[0], " ".join(f"{v:.4f}" for v in row[1:])) for row in gt]
    listing["depth"] = sorted(listing["depth"])[:n]
    for name, items in listing.items():
        (out / f"{name}.txt").write_text("".join(f"{t:.6f} {rest}\n" for t, rest in sorted(items)))
    shutil.copy(tum / "camera.json", out / "camera.json")
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, nargs="+", default=[80, 160, 400])
    ap.add_argument("--work", default="/tmp/scanmap-bench")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--tum-frames", type=int, nargs="*", default=[],
                    help="also 640 x 480 sessions of these frame counts from the TUM slice (e.g. 400)")
    ap.add_argument("--tum", default=str(Path(__file__).resolve().parents[2] / "shared" / "data" / "tum_fr1_rpy"))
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
    for n in args.tum_frames:
        sess = _tum_session(work, Path(args.tum), n)
        load = os.getloadavg()[0]
        wall, cpu, rss = _run(["reconstruct", str(sess), "-o", str(work / f"out_tum{n}"), "--quiet"])
        rep = json.loads((work / f"out_tum{n}" / "report.json").read_text())
        res[f"tum{n}"] = {"wall_s": wall, "cpu_s": cpu, "pipeline_s": rep["timings_s"]["total"], "peak_rss_gib": rss,
                          "load_before": load, "load_after": os.getloadavg()[0], "stages_s": rep["timings_s"]}
        print(json.dumps({f"tum{n}": res[f"tum{n}"]}), flush=True)
    if 80 in res and 160 in res:
        res["ratio_160_vs_80"] = res[160]["pipeline_s"] / res[80]["pipeline_s"]
        # the wall clock of a shared machine measures the neighbours too: CPU is the fair ratio
        res["cpu_ratio_160_vs_80"] = res[160]["cpu_s"] / res[80]["cpu_s"]
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
