"""Benchmark: one 10-image group stitched (target <= 1 s on this machine).

    PYTHONPATH=. python bench/bench_stitch.py [--session SESSION] [--repeat 3]

Without --session a 10-frame pan over a textured box corner is rendered at the simulator's O3D301
size (352 x 264) into a temporary session. The whole stage is timed (frames read, 8-bit scaling,
SIFT, 45 pair matches + homographies + decompositions + joint refinements, panorama), best of
--repeat, and printed with its ratio to the 1 s target and the machine's load average.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--session")
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    from scanmap.config import StitchConfig
    from scanmap.session import open_session
    from pipelines.stitching.run import run_stitching
    from pipelines.stitching.synthetic import sweep_poses, write_synthetic_session

    with tempfile.TemporaryDirectory() as tmp:
        if a.session:
            session = open_session(a.session)
            session.frames = session.frames[:10]
        else:
            p = Path(tmp) / "session"
            write_synthetic_session(p, sweep_poses(10, pan_m=0.5), width=352, height=264, f=480.0)
            session = open_session(p)
        cfg = StitchConfig(binning="coordinate", bin_tolerance=1e9, max_group_size=10, merge_groups=False)
        times, cpus = [], []
        for _ in range(a.repeat):
            t0, c0 = time.perf_counter(), time.process_time()
            res = run_stitching(session, cfg)
            times.append(time.perf_counter() - t0)
            cpus.append(time.process_time() - c0)
        best = min(times)
        g = res.groups[0]
        print(f"frames {len(g.frames)}  pairs stitched {len(res.pairs)}/{len(g.frames) * (len(g.frames) - 1) // 2}  "
              f"panorama frames {len(g.panoramas[0].members) if g.panoramas else 0}")
        print(f"best of {a.repeat}: {best:.3f} s  (all: {', '.join(f'{t:.3f}' for t in times)})  "
              f"ratio to the 1 s target: {best / 1.0:.2f}  load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
        # on a shared, overloaded machine wall time mostly measures the other processes; CPU time
        # (all threads of this process) is what the stage itself costs
        print(f"CPU time best {min(cpus):.3f} s  (all: {', '.join(f'{c:.3f}' for c in cpus)})  "
              f"ratio to the 1 s target: {min(cpus):.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
