"""Batch of sessions on Dask: 8 sample-size sessions on a 2-worker LocalCluster vs one after the other.

Figures (one run, ratios from the same run):
- speed-up: wall time one after the other (see below) / wall time of `scanmap reconstruct S1 ... S8
  --workers 2` (cluster start-up included). Target >= 1.7x on 2 cores.
- outputs: the batch's files against the `--workers 1` run's and the in-process run's, byte for byte
  (map.ply, camera_poses.txt, every export) and report.json without its timings and frame-cache counts
  (the stitching thread's reads interleave with the other stages'). They must be identical: OpenMP
  and BLAS run one thread in all three.
- overhead per session: (a) a no-op task through the same run_batch on a warm 2-worker cluster
  (scheduler round trip, serialisation of the config and of the record); (b) in the real batch,
  (wall x workers - sum of the tasks' own time) / sessions: start-up, imports, idle tail. Target < 1 s.

"One after the other" is measured two ways, both printed:
- `speedup_vs_one_worker`: the same command with `--workers 1`: one session at a time on a one-worker
  cluster, which has the whole machine (OpenCV's pool and the stitching thread on every core: a sample
  session uses ~1.4 of 2 cores alone), so on 2 cores no batch can be 2x faster than this: what the
  user gets by asking for one worker instead of two.
- `speedup_vs_in_process`: one process running the sessions one after the other through the same task
  function with the batch's own one-thread share (OMP/BLAS/OpenCV at 1, no stitching thread): the
  batch's parallel efficiency, the same work and the same floats.
The machine's own ceiling is measured in the same run, before and after the batches
(`machine_parallel_throughput`): a pure-Python loop alone, then one copy per worker at once; the
ratio (copies x time alone / time of all at once) is what this VM gives two independent CPU-bound
processes at that moment. On a VM whose vCPUs share a host core it is well below 2, and no batch can
beat it; `efficiency_vs_in_process` is the speed-up over the
one-thread in-process run divided by that ceiling (mean of before and after).
Sessions are simulated first (30 frames like data_samples/sample, seeds 101-108; not timed). The
machine's load average (1 min) is printed at the start and end of every run.

    PYTHONPATH=. python bench/bench_batch.py [--sessions 8] [--frames 30] [--workers 2] [--config F.toml]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}

_SEQUENTIAL = (
    "import functools, json, sys\n"
    "from scanmap import batch, threads\n"
    "threads.set_share(1)\n"
    "from scanmap.commands.reconstruct import reconstruct_one\n"
    "from scanmap.config import load_config\n"
    "cfg = load_config(sys.argv[1] or None)\n"
    "work = functools.partial(reconstruct_one, cfg=cfg, options={})\n"
    "jobs = batch.plan_jobs(sys.argv[3:], sys.argv[2])\n"
    "print(json.dumps([batch.run_job(work, j) for j in jobs], default=float))\n"
)


_SPIN = "import time\nt = time.process_time()\nsum(i * i for i in range(12_000_000))\nprint(time.process_time() - t)"


def _ceiling(copies: int) -> dict:
    """The VM's throughput for ``copies`` independent CPU-bound processes, against one alone."""
    def run(k: int) -> float:
        t = time.perf_counter()
        procs = [subprocess.Popen([sys.executable, "-c", _SPIN], stdout=subprocess.PIPE) for _ in range(k)]
        for p in procs:
            p.communicate()
        return time.perf_counter() - t
    alone, together = run(1), run(copies)
    return {"alone_s": round(alone, 2), "together_s": round(together, 2),
            "throughput": round(copies * alone / together, 3)}


def _noop(source: str, out: str, progress, cfg=None) -> dict:
    return {"files": {}}


def _noop_overhead(workers: int, n: int) -> float:
    """Seconds per no-op task through run_batch on a warm cluster (the config travels with each)."""
    import functools

    from scanmap import batch
    from scanmap.config import load_config

    work = functools.partial(_noop, cfg=load_config(None))
    jobs = [batch.Job(f"noop{k}", "/nonexistent", "/nonexistent") for k in range(n)]
    with batch.dask_client(None, workers) as client:
        batch.run_batch(client, jobs[:workers], work)       # warm: workers started, modules imported
        t = time.perf_counter()
        batch.run_batch(client, jobs, work)
        return (time.perf_counter() - t) * workers / n


def _compare(a: Path, b: Path) -> dict:
    """Files byte-identical between two output folders, and whether the reports agree without timings."""
    same, differ = [], []
    for f in sorted(p.name for p in b.iterdir() if p.is_file() and p.suffix != ".html" and p.name != "report.json"):
        (same if (a / f).is_file() and (a / f).read_bytes() == (b / f).read_bytes() else differ).append(f)
    ra, rb = (json.loads((d / "report.json").read_text()) for d in (a, b))
    for r in (ra, rb):
        r.pop("timings_s"), r.pop("frame_cache", None)
    for r in (ra, rb):    # a batch's sessions run their stages on one thread, the in-process run on one per core
        r.get("config", {}).get("reconstruct", {}).pop("workers", None)
        r.pop("stitching", None)   # its panorama paths name the output folder
    return {"identical": same, "different": differ, "report_equal": ra == rb, "report_close": _close(ra, rb)}


def _close(a, b, rel: float = 1e-9, abs_tol: float = 1e-9) -> bool:
    """Equal JSON values, floats within `rel` or `abs_tol` (numpy's alignment-dependent SIMD sums move
    last bits; a correction of 1e-13 mm, a numerical zero, is not relatively close to 4e-13)."""
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_close(a[k], b[k], rel, abs_tol) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_close(x, y, rel, abs_tol) for x, y in zip(a, b))
    if isinstance(a, float) and isinstance(b, (int, float)):
        return abs(a - b) <= max(rel * max(abs(a), abs(b)), abs_tol) or a == b
    return a == b


def _outputs(batch: Path, other: Path, names: list[str]) -> dict:
    """How the batch's output folders compare with another run's, session by session."""
    c = {n: _compare(batch / n, other / n) for n in names}
    return {"all_files_identical": all(not x["different"] for x in c.values()),
            "maps_and_poses_identical": all({"map.ply", "camera_poses.txt"} <= set(x["identical"]) for x in c.values()),
            "reports_equal": sum(x["report_equal"] for x in c.values()),
            "reports_close": sum(x["report_close"] for x in c.values()),
            "different_files": {n: x["different"] for n, x in c.items() if x["different"]}}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sessions", type=int, default=8)
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--config", default="", help="reconstruction config (default: the defaults)")
    ap.add_argument("--work", default="/tmp/scanmap-bench-batch")
    ap.add_argument("--no-one-worker", dest="one_worker", action="store_false",
                    help="skip the run with --workers 1")
    ap.add_argument("--no-in-process", dest="in_process", action="store_false",
                    help="skip the in-process run one after the other")
    args = ap.parse_args()
    work = Path(args.work)
    py = sys.executable
    sessions = []
    for k in range(args.sessions):
        sim = work / f"cell{101 + k}"
        if not (sim / "session" / "session.json").is_file():
            subprocess.run([py, "-m", "scanmap", "simulate", str(sim), "--seed", str(101 + k), "--frames",
                            str(args.frames), "--faults", "all", "--quiet"], check=True, env=ENV)
        sessions.append(str(sim / "session"))

    load = {}
    ceiling = {"before": _ceiling(args.workers)}
    seq_wall, seq = None, []
    if args.in_process:
        t = time.perf_counter()
        load["in_process_start"] = os.getloadavg()[0]
        one_thread = {k: "1" for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")}
        r = subprocess.run([py, "-c", _SEQUENTIAL, args.config, str(work / "seq"), *sessions], check=True,
                           capture_output=True, text=True, env={**ENV, **one_thread})
        seq_wall = time.perf_counter() - t
        load["in_process_end"] = os.getloadavg()[0]
        seq = json.loads(r.stdout.strip().splitlines()[-1])
        assert all(x["status"] == "ok" for x in seq), [x["error"] for x in seq]

    def batch_run(workers: int, out: Path) -> float:
        load[f"{workers}_workers_start"] = os.getloadavg()[0]
        t = time.perf_counter()
        cmd = [py, "-m", "scanmap", "reconstruct", *sessions, "-o", str(out), "--workers",
               str(workers), "--quiet"] + (["--config", args.config] if args.config else [])
        subprocess.run(cmd, check=True, env=ENV)
        load[f"{workers}_workers_end"] = os.getloadavg()[0]
        return time.perf_counter() - t

    one_wall = batch_run(1, work / "batch1") if args.one_worker else None
    batch_wall = batch_run(args.workers, work / "batch")
    ceiling["after"] = _ceiling(args.workers)
    summary = json.loads((work / "batch" / "batch.json").read_text())

    names = [s["name"] for s in summary["sessions"]]
    # against --workers 1 (the same one-thread processes) the files must be byte-identical
    vs_one = _outputs(work / "batch", work / "batch1", names) if args.one_worker else None
    vs_in_process = _outputs(work / "batch", work / "seq", names) if seq else None
    ceiling_mean = sum(c["throughput"] for c in ceiling.values()) / len(ceiling)
    task_s = sum(s["seconds"] for s in summary["sessions"])
    res = {
        "sessions": args.sessions, "frames": args.frames, "workers": args.workers,
        "sequential_wall_s": seq_wall, "one_worker_wall_s": one_wall, "batch_wall_s": batch_wall,
        "speedup_vs_one_worker": None if one_wall is None else one_wall / batch_wall,
        "speedup_vs_in_process": seq_wall / batch_wall if seq_wall else None,
        "machine_parallel_throughput": ceiling,
        "efficiency_vs_in_process": seq_wall / batch_wall / ceiling_mean if seq_wall else None,
        "sequential_task_s": [round(s["seconds"], 2) for s in seq],
        "batch_task_s": [round(s["seconds"], 2) for s in summary["sessions"]],
        "overhead_per_session_in_batch_s": (batch_wall * args.workers - task_s) / args.sessions,
        "overhead_per_noop_task_s": _noop_overhead(args.workers, 40),
        "outputs_vs_one_worker": vs_one, "outputs_vs_in_process": vs_in_process,
        "loadavg_1min": load,
    }
    print(json.dumps(res, indent=1, default=float))


if __name__ == "__main__":
    main()
