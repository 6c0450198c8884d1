"""``scanmap reconstruct SESSION [SESSION ...] -o OUT``: fused map, obstacles, exports and report."""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

HELP = "reconstruct sessions into a fused map, conservative obstacle boxes, planner exports and a report"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("sessions", nargs="+", metavar="SESSION",
                        help="scanmap session folder(s); TUM RGB-D and Redwood folders work too")
    parser.add_argument("-o", "--out", required=True, help="output folder (one sub-folder per session if several)")
    parser.add_argument("--config", help="TOML config file (sections poses, clouds, registration, fusion, obstacles, reconstruct)")
    parser.add_argument("--voxel", type=float, help="fusion voxel size in metres (overrides [fusion] voxel_size)")
    parser.add_argument("--workers", type=int, default=1, help="sessions processed in parallel (processes)")
    parser.add_argument("--mesh", action="store_true", help="also write mesh.ply (TSDF)")
    parser.add_argument("--quiet", action="store_true", help="no progress on stderr")
    parser.add_argument("--calibration", metavar="CAL.json", help="`scanmap calibrate hand-eye` result (T_base_vr): exports in the robot base frame")
    parser.add_argument("--frame", choices=["map", "floor", "robot"], help="frame of the exports (default: robot with --calibration, else map)")
    parser.add_argument("--crop", metavar="x0,y0,z0,x1,y1,z1", help="only this box (export frame, m) makes obstacles")
    parser.add_argument("--robot", metavar="ROBOT.urdf", help="the robot, carved out of its own map (with --joints and --calibration)")
    parser.add_argument("--joints", metavar="JOINTS.csv", help="joint angles: header of joint names (t first optional), one line per configuration")


class _Progress:
    """One status line per stage on stderr: `name: stage 12/80`, rewritten in place on a terminal."""

    def __init__(self, name: str, quiet: bool):
        self.name, self.quiet = name, quiet
        self.tty = sys.stderr.isatty()
        self.last = ("", -1.0)

    def __call__(self, stage: str, i: int, n: int) -> None:
        if self.quiet:
            return
        now = time.monotonic()
        if self.tty:
            end = "\n" if i == n else "\r"
            print(f"{self.name}: {stage} {i}/{n}", end=end, file=sys.stderr, flush=True)
        elif i == n or stage != self.last[0] or now - self.last[1] > 5:
            print(f"{self.name}: {stage} {i}/{n}", file=sys.stderr, flush=True)
            self.last = (stage, now)


def _overrides(args) -> dict:
    ov: dict = {}
    if args.voxel is not None:
        ov.setdefault("fusion", {})["voxel_size"] = args.voxel
    if args.mesh:
        ov.setdefault("fusion", {})["tsdf_mesh"] = True
    ob = {k: v for k, v in (("calibration", args.calibration), ("frame", args.frame), ("robot_urdf", args.robot),
                            ("robot_joints", args.joints)) if v is not None}
    if args.crop is not None:
        from scanmap.errors import ScanmapError

        try:
            ob["crop"] = [float(v) for v in args.crop.split(",")]
        except ValueError:
            raise ScanmapError(f"--crop must be six numbers x0,y0,z0,x1,y1,z1, got {args.crop!r}") from None
    if ob:
        ov.setdefault("obstacles", {}).update(ob)
    return ov


def reconstruct_one(session_path: str, out: str, config: str | None, overrides: dict, quiet: bool) -> dict:
    """Open and reconstruct one session; returns a small summary (runs in a worker process too)."""
    from scanmap.config import load_config
    from scanmap.session import open_session

    from pipelines.reconstruct import reconstruct

    cfg = load_config(config, overrides)
    session = open_session(session_path)
    for w in session.warnings:
        print(f"warning: {session.name}: {w}", file=sys.stderr)
    res = reconstruct(session, cfg, out, progress=_Progress(session.name, quiet))
    r = res.report
    return {"session": session_path, "out": str(out), "frames": r["frames"], "used": r["frames_used"],
            "map_points": r["map_points"], "boxes": (r["obstacles"] or {}).get("boxes", 0),
            "seconds": r["timings_s"]["total"]}


def _worker(job):
    from scanmap.errors import ScanmapError

    try:
        return job[0], reconstruct_one(*job), None
    except ScanmapError as exc:
        return job[0], None, str(exc)
    except Exception as exc:  # a bug in one session must not stop the others; the message names it
        return job[0], None, f"{type(exc).__name__}: {exc}"


def run(args: argparse.Namespace) -> int:
    from scanmap.config import load_config
    from scanmap.errors import ScanmapError

    overrides = _overrides(args)
    cfg = load_config(args.config, overrides)  # fail early on a bad config, before any work
    from pipelines.obstacles.cell import load_cell

    load_cell(cfg.obstacles)  # ... and on a bad calibration, robot, joints or crop
    if args.voxel is not None and not args.voxel > 0:
        raise ScanmapError(f"--voxel must be positive, got {args.voxel}")
    out = Path(args.out)
    jobs = []
    names: set[str] = set()
    for s in args.sessions:
        p = Path(s)
        if len(args.sessions) == 1:
            target = out
        else:
            name = p.resolve().parent.name if p.name == "session" else p.name
            base, k = name, 1
            while name in names:
                k += 1
                name = f"{base}-{k}"
            names.add(name)
            target = out / name
        jobs.append((s, str(target), args.config, overrides, args.quiet))
    if len(jobs) == 1:
        summary = reconstruct_one(*jobs[0])
        print(f"{summary['session']}: {summary['used']}/{summary['frames']} frames, {summary['map_points']} map "
              f"points, {summary['boxes']} boxes in {summary['seconds']:.1f} s -> {summary['out']}", file=sys.stderr)
        return 0
    failures = 0
    workers = max(1, min(args.workers, len(jobs)))
    if workers == 1:
        results = map(_worker, jobs)
    else:
        import multiprocessing as mp

        pool = mp.get_context("spawn").Pool(workers)
        results = pool.imap_unordered(_worker, jobs)
    try:
        for path, summary, err in results:
            if err is not None:
                failures += 1
                print(f"error: {path}: {err}", file=sys.stderr)
            else:
                print(f"{path}: {summary['used']}/{summary['frames']} frames, {summary['map_points']} map points, "
                      f"{summary['boxes']} boxes in {summary['seconds']:.1f} s -> {summary['out']}", file=sys.stderr)
    finally:
        if workers > 1:
            pool.close()
            pool.join()
    if failures:
        print(f"{failures} of {len(jobs)} sessions failed", file=sys.stderr)
        return 1
    return 0
