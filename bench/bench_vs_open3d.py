"""Whole reconstruction against an Open3D-only baseline, on the same session in the same run.

The baseline is what a user could write in twenty lines of Open3D: every frame's depth with its
tracker pose (no fault repair, no registration) integrated into an ``open3d.t.geometry.VoxelBlockGrid``
TSDF at 1 cm, then a point cloud extracted. ``scanmap reconstruct`` runs with the default config
(stitching and report included) in this process, its per-stage times taken from report.json.
Printed: both times, the recording's duration, and the ratios (scanmap / baseline, scanmap / recording),
wall-clock and CPU (process time, all threads: on a shared, loaded machine the wall ratio measures the
neighbours as much as the code), and each stage's wall and CPU time (of the thread that ran it).

Sessions (default both): an 80-frame 352 x 264 simulated scan (``scanmap simulate``, seed 7, made
once in --work, not timed) and the 129-frame 640 x 480 real TUM slice ``../shared/data/tum_fr1_rpy``.

    PYTHONPATH=. python bench/bench_vs_open3d.py [--sessions sim tum] [--frames 80] [--work /tmp/scanmap-vs-o3d]

``--profile DIR`` instead profiles each session's reconstruction (no baseline, no ratios): cProfile on
process CPU time, with one worker so that stitching runs in the profiled thread (cProfile sees one
thread only; the stages' CPU is then their sum, not the overlapped run timed above), written to
``DIR/NAME.prof`` with its top lines printed by own and by cumulative time.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def open3d_baseline(session, voxel: float = 0.01, depth_max: float = 5.0) -> dict:
    """Seconds to read every frame, integrate it at its tracker pose and extract the TSDF's points."""
    import open3d as o3d
    import open3d.core as o3c

    from scanmap.camera import radial_to_z

    t0, c0 = time.perf_counter(), time.process_time()
    cam = session.camera
    _, T_world_camera, valid = session.camera_poses_prior()
    vbg = o3d.t.geometry.VoxelBlockGrid(attr_names=("tsdf", "weight"), attr_dtypes=(o3c.float32, o3c.float32),
                                        attr_channels=((1), (1)), voxel_size=voxel, block_resolution=16,
                                        block_count=50000, device=o3c.Device("CPU:0"))
    K = o3c.Tensor(np.asarray(cam.K, dtype=np.float64))
    n = 0
    for k, rec in enumerate(session.frames):
        if not valid[k]:
            continue
        fr = session.load_frame(rec)
        z = np.where(fr.valid, fr.depth_m, 0).astype(np.float32)
        if cam.depth != "z":
            z = np.nan_to_num(radial_to_z(z, cam).astype(np.float32), nan=0.0)
        depth = o3d.t.geometry.Image(o3c.Tensor(z))
        extr = o3c.Tensor(np.linalg.inv(T_world_camera[k]))
        coords = vbg.compute_unique_block_coordinates(depth, K, extr, 1.0, depth_max)
        vbg.integrate(coords, depth, K, extr, 1.0, depth_max)
        n += 1
    points = len(vbg.extract_point_cloud().point.positions)
    return {"seconds": time.perf_counter() - t0, "cpu_s": time.process_time() - c0, "frames": n, "points": points}


def scanmap_reconstruct(session, out: Path) -> dict:
    """The default reconstruction's wall and CPU seconds, with each stage's wall time (report.json) and
    the CPU time of the thread that ran it (``stage_cpu_s``: stitching runs in its own thread; the
    worker threads of Open3D, OpenCV and BLAS are not counted there, only in the process's ``cpu_s``)."""
    from contextlib import contextmanager

    import pipelines.reconstruct as rec
    from scanmap.config import Config

    stage_cpu: dict[str, float] = {}
    plain = rec.timed

    @contextmanager
    def timed(timings, name):
        c = time.thread_time()
        try:
            with plain(timings, name):
                yield
        finally:
            stage_cpu[name] = time.thread_time() - c

    t0, c0 = time.perf_counter(), time.process_time()
    rec.timed = timed
    try:
        res = rec.reconstruct(session, Config(), out)
    finally:
        rec.timed = plain
    return {"seconds": time.perf_counter() - t0, "cpu_s": time.process_time() - c0, "stages_s": res.report["timings_s"],
            "stage_cpu_s": stage_cpu, "map_points": res.report["map_points"], "frames_used": res.report["frames_used"]}


def profile_reconstruct(session, out: Path, prof: Path, top: int = 25) -> None:
    """cProfile (process CPU time) of the default reconstruction with one worker, dumped to `prof`."""
    import cProfile
    import dataclasses
    import pstats

    import pipelines.reconstruct as rec
    from scanmap.config import Config

    cfg = Config()
    cfg = dataclasses.replace(cfg, reconstruct=dataclasses.replace(cfg.reconstruct, workers=1))
    pr = cProfile.Profile(time.process_time)
    c0 = time.process_time()
    pr.enable()
    try:
        res = rec.reconstruct(session, cfg, out)
    finally:
        pr.disable()
    pr.dump_stats(str(prof))
    print(f"{prof.stem}: {time.process_time() - c0:.1f} s CPU; stages (wall s): "
          + ", ".join(f"{k} {v:.1f}" for k, v in res.report["timings_s"].items()), flush=True)
    for key in ("tottime", "cumulative"):
        pstats.Stats(str(prof)).sort_stats(key).print_stats(top)


def _sim_session(work: Path, frames: int, seed: int) -> Path:
    sim = work / f"sim{frames}-seed{seed}"
    if not (sim / "session" / "session.json").is_file():
        subprocess.run([sys.executable, "-m", "scanmap", "simulate", str(sim), "--seed", str(seed), "--frames",
                        str(frames), "--quiet"], check=True, cwd=ROOT)
    return sim / "session"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sessions", nargs="+", default=["sim", "tum"], help="sim, tum, or session folders")
    ap.add_argument("--frames", type=int, default=80, help="frames of the simulated scan")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--work", default="/tmp/scanmap-vs-o3d")
    ap.add_argument("--json", help="also write the figures here")
    ap.add_argument("--tum", help="the TUM slice (default: ../shared/data/tum_fr1_rpy)")
    ap.add_argument("--profile", metavar="DIR", help="profile each session's reconstruction into DIR/NAME.prof instead")
    args = ap.parse_args()
    sys.path.insert(0, str(ROOT))
    from scanmap.session import open_session

    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    # shared/ sits beside the repository, or one level up from a git worktree (as tests/conftest.py)
    tum = Path(args.tum) if args.tum else next(
        (p for p in (ROOT.parent / "shared" / "data" / "tum_fr1_rpy", ROOT.parents[1] / "shared" / "data" / "tum_fr1_rpy")
         if p.is_dir()), ROOT.parent / "shared" / "data" / "tum_fr1_rpy")
    results = {}
    for name in args.sessions:
        path = _sim_session(work, args.frames, args.seed) if name == "sim" else tum if name == "tum" else Path(name).resolve()
        session = open_session(path)
        label = name if name in ("sim", "tum") else (path.parent.name if path.name == "session" else path.name)
        if args.profile:
            Path(args.profile).mkdir(parents=True, exist_ok=True)
            profile_reconstruct(session, work / f"profile-{label}", Path(args.profile) / f"{label}.prof")
            continue
        t = np.array([f.t for f in session.frames])
        recording_s = float(t[-1] - t[0]) * len(t) / max(len(t) - 1, 1)   # n frame periods
        load0 = os.getloadavg()[0]
        base = open3d_baseline(session)
        ours = scanmap_reconstruct(session, work / f"out-{label}")
        r = {"session": str(path), "frames": len(session.frames),
             "size": f"{session.camera.width}x{session.camera.height}", "recording_s": recording_s,
             "open3d_baseline": base, "scanmap": ours,
             "ratio_vs_baseline": ours["seconds"] / base["seconds"], "ratio_vs_recording": ours["seconds"] / recording_s,
             "cpu_ratio_vs_baseline": ours["cpu_s"] / base["cpu_s"], "load_average": [load0, os.getloadavg()[0]]}
        results[name] = r
        st = ", ".join(f"{k} {v:.1f}/{ours['stage_cpu_s'].get(k, float('nan')):.1f}"
                       for k, v in ours["stages_s"].items() if k != "total")
        print(f"{name}: {r['frames']} frames {r['size']} ({recording_s:.1f} s recorded): open3d baseline "
              f"{base['seconds']:.1f} s, scanmap {ours['seconds']:.1f} s (stages wall/thread CPU: {st}); ratio {r['ratio_vs_baseline']:.2f}x "
              f"the baseline, {r['ratio_vs_recording']:.2f}x the recording; CPU {ours['cpu_s']:.1f} s vs "
              f"{base['cpu_s']:.1f} s ({r['cpu_ratio_vs_baseline']:.2f}x); load average {load0:.1f} -> "
              f"{r['load_average'][1]:.1f}", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1) + "\n")


if __name__ == "__main__":
    main()
