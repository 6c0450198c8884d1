"""``scanmap reconstruct SESSION [SESSION ...] -o OUT``: fused map, obstacles, exports and report."""
from __future__ import annotations

import argparse
import sys
import time

HELP = "reconstruct sessions into a fused map, conservative obstacle boxes, planner exports and a report"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("sessions", nargs="+", metavar="SESSION",
                        help="scanmap session folder(s); TUM RGB-D and Redwood folders work too")
    parser.add_argument("-o", "--out", required=True, help="output folder (one sub-folder per session if several)")
    parser.add_argument("--config", help="TOML config file (sections poses, clouds, registration, fusion, obstacles, reconstruct)")
    parser.add_argument("--voxel", type=float, help="fusion voxel size in metres (overrides [fusion] voxel_size)")
    parser.add_argument("--scheduler", metavar="ADDRESS",
                        help="Dask scheduler (tcp://HOST:8786) to run the sessions on; default: a local cluster")
    parser.add_argument("--workers", type=int, help="local cluster: worker processes, one session each at a time "
                        "(default: one per core, at most one per session); one session: threads for its "
                        "independent stages (default [reconstruct] workers: one per core)")
    parser.add_argument("--worker-memory", metavar="SIZE",
                        help="local cluster: memory limit per worker, e.g. 4GB (default: the memory shared out)")
    parser.add_argument("--batch-timeout", type=float, metavar="SECONDS",
                        help="several sessions: report the sessions not finished after this long as failed "
                        "(default: no limit; a cluster left without workers for 2 min gives up anyway)")
    parser.add_argument("--mesh", action="store_true", help="also write mesh.ply (TSDF)")
    parser.add_argument("--name", help="model name and prefix of the names in every obstacle export (default: the session's name)")
    parser.add_argument("--quiet", action="store_true", help="no progress on stderr")
    parser.add_argument("--calibration", metavar="CAL.json", help="`scanmap calibrate hand-eye` result (T_base_vr): exports in the robot base frame")
    parser.add_argument("--frame", choices=["map", "floor", "robot", "reference"],
                        help="frame of the exports (default: robot with --calibration, else map; reference: the "
                             "session's static reference tracker, a cell origin that survives base-station re-solves)")
    parser.add_argument("--crop", metavar="x0,y0,z0,x1,y1,z1", help="only this box (export frame, m) makes obstacles")
    parser.add_argument("--robot", metavar="ROBOT.urdf", help="the robot, carved out of its own map (with --joints and --calibration)")
    parser.add_argument("--joints", metavar="JOINTS.csv", help="joint angles: header of joint names (t first optional), one line per configuration")


class _Progress:
    """One status line per stage on stderr, `name: stage 12/80, 34 s left`, rewritten in place on a
    terminal. The time left is the stage's own rate so far (items done since its first report)."""

    def __init__(self, name: str, quiet: bool, stream=None, clock=time.monotonic):
        self.name, self.quiet = name, quiet
        self.stream, self.clock = stream, clock
        self.tty = (stream or sys.stderr).isatty()
        self.last = ("", -1.0)
        self.started: dict[str, tuple[float, int]] = {}   # stage -> (time, items) at its first report

    def line(self, stage: str, i: int, n: int, now: float) -> str:
        t0, i0 = self.started.setdefault(stage, (now, i))
        text = f"{self.name}: {stage} {i}/{n}"
        if i < n and i > i0 and now > t0:
            left = (n - i) * (now - t0) / (i - i0)
            text += f", {left:.0f} s left" if left < 600 else f", {left / 60:.0f} min left"
        return text

    def __call__(self, stage: str, i: int, n: int) -> None:
        if self.quiet:
            return
        out = self.stream or sys.stderr
        now = self.clock()
        text = self.line(stage, i, n, now)
        if self.tty:
            print(text + "\x1b[K", end="\n" if i == n else "\r", file=out, flush=True)
        elif i == n or stage != self.last[0] or now - self.last[1] > 5:
            print(text, file=out, flush=True)
            self.last = (stage, now)


def _overrides(args) -> dict:
    ov: dict = {}
    if args.voxel is not None:
        ov.setdefault("fusion", {})["voxel_size"] = args.voxel
    if args.mesh:
        ov.setdefault("fusion", {})["tsdf_mesh"] = True
    if args.name:
        ov.setdefault("reconstruct", {})["export_name"] = args.name
    # paths made absolute here: the sessions may run on Dask workers with another working directory
    ob = {k: v if k == "frame" else _absolute(v) for k, v in (
        ("calibration", args.calibration), ("frame", args.frame), ("robot_urdf", args.robot),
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


PATH_FIELDS = {"obstacles": ("calibration", "robot_urdf", "robot_joints")}   # config fields naming files


def _absolute(path: str, base: str | None = None) -> str:
    """``path`` made absolute against ``base`` (default: the working directory); "" and URLs as they are."""
    from pathlib import Path

    from scanmap.batch import is_url

    if not path or is_url(path):
        return path
    p = Path(path).expanduser()
    return str(p if p.is_absolute() else (Path(base) if base else Path.cwd()).resolve() / p)


def absolute_paths(cfg, config_path: str | None = None):
    """The config with its file paths made absolute: relative ones written in the config file are
    relative to that file's folder (the command line's were made absolute against the working
    directory already). Every task of a batch gets the same, wherever its worker runs."""
    from pathlib import Path

    base = str(Path(config_path).resolve().parent) if config_path else None
    for section, names in PATH_FIELDS.items():
        sec = getattr(cfg, section)
        for name in names:
            setattr(sec, name, _absolute(getattr(sec, name), base))
    return cfg


def session_options(args) -> dict:
    """Per-session options beyond the config, the same for every session of a run: plain data (they
    travel to Dask workers with each task) that :func:`reconstruct_one` applies to its session."""
    return {}


def reconstruct_one(source: str, out: str, progress=None, *, cfg, options: dict | None = None) -> dict:
    """Open and reconstruct one session: the work of one batch task, on a Dask worker or in this
    process (a single session); returns its figures and files."""
    from scanmap.errors import warn
    from scanmap.session import open_session

    from pipelines.reconstruct import reconstruct

    session = open_session(source)
    for w in session.warnings:
        warn(f"{session.name}: {w}")
    res = reconstruct(session, cfg, out, progress=progress)
    r = res.report
    return {"frames": r["frames"], "used": r["frames_used"], "map_points": r["map_points"],
            "boxes": (r["obstacles"] or {}).get("boxes", 0), "seconds": r["timings_s"]["total"],
            "files": dict(res.files)}


def _line(rec: dict) -> str:
    f = rec["figures"]
    return (f"{rec['source']}: {f['used']}/{f['frames']} frames, {f['map_points']} map points, {f['boxes']} boxes "
            f"in {rec['seconds']:.1f} s -> {rec['out']}")


def run(args: argparse.Namespace) -> int:
    import functools
    import os

    from scanmap import batch
    from scanmap.config import load_config
    from scanmap.errors import ScanmapError

    cfg = absolute_paths(load_config(args.config, _overrides(args)), args.config)  # fail early on a bad config
    from pipelines.obstacles.cell import load_cell

    load_cell(cfg.obstacles)  # ... and on a bad calibration, robot, joints or crop
    if args.voxel is not None and not args.voxel > 0:
        raise ScanmapError(f"--voxel must be positive, got {args.voxel}")
    jobs = batch.plan_jobs(args.sessions, args.out)
    if args.batch_timeout is not None and not args.batch_timeout > 0:
        raise ScanmapError(f"--batch-timeout must be positive, got {args.batch_timeout}")
    if args.workers is not None and args.workers < 1:
        raise ScanmapError(f"--workers must be at least 1, got {args.workers}")
    single = len(jobs) == 1 and not args.scheduler
    if single and args.workers is not None:
        cfg.reconstruct.workers = args.workers
    # in a batch, [reconstruct] workers = 0 is each worker's share of its machine's cores (batch.thread_shares)
    work = functools.partial(reconstruct_one, cfg=cfg, options=session_options(args))
    if single:
        # no cluster start-up for one session: the same task function, in this process
        rec = batch.run_job(work, jobs[0], progress=None if args.quiet else _Progress(jobs[0].name, False))
        if rec["status"] != "ok":
            raise ScanmapError(rec["error"])
        print(_line(rec), file=sys.stderr)
        return 0
    from scanmap.commands._batch_view import BatchView

    view = BatchView(len(jobs), args.quiet, _line)
    workers = args.workers or min(len(jobs), os.cpu_count() or 1)
    with batch.dask_client(args.scheduler, workers, args.worker_memory) as client:
        summary = batch.run_batch(client, jobs, work, on_progress=view.stage, on_done=view.done,
                                  timeout_s=args.batch_timeout)
    paths = batch.write_summary(summary, batch.location(args.out))
    view.close(summary, paths["index"])
    return 1 if summary["failed"] else 0
