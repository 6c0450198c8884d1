"""Benchmark `scanmap record`: CPU share and dropped frames at 25 fps 352x264 + a 250 Hz tracker,
and repeated kill -9 crash safety.

    python bench/bench_record.py --duration 300            # the 5-minute target
    python bench/bench_record.py --duration 30             # quick run
    python bench/bench_record.py --kill-reps 20            # kill -9 at random moments, 20 times

The camera simulator runs in its own process (PCIC on loopback, like a real camera), the tracker is
either a feeder process writing 250 Hz csv pose lines into a pseudo-terminal (``--tracker pty``, the
default: the recorder parses serial lines as it would from a real bridge) or the in-process
simulated tracker (``--tracker sim``, whose pose generation and fault model then count against the
recorder). CPU share = (user + sys CPU time of the recorder process) / its wall time.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}



def _stop(cam, trk, fds) -> None:
    """End the camera simulator and the pty tracker feeder processes, close the pty."""
    cam.terminate()
    cam.wait()
    if trk is not None:
        trk.terminate()
        trk.wait()
        for fd in fds:
            os.close(fd)

def free_port() -> int:
    import socket

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


def start_camera(fps: float) -> tuple[subprocess.Popen, int]:
    port = free_port()
    p = subprocess.Popen([sys.executable, "-m", "devices.ifm.simulator", "--port", str(port), "--fps", str(fps)],
                         env=ENV, cwd=ROOT, stdout=subprocess.PIPE, text=True)
    p.stdout.readline()                 # "serving ... on ifm://..."
    return p, port


FEEDER = r"""
import os, sys, time, math
fd = int(sys.argv[1]); rate = float(sys.argv[2])
t0 = time.monotonic(); k = 0
while True:
    due = t0 + k / rate
    now = time.monotonic()
    if due > now:
        time.sleep(due - now)
    t = k / rate
    line = "%.4f,%.5f,%.5f,1.30000,0,0,%.6f,%.6f,1\n" % (t, 1.5 * math.cos(t / 6), math.sin(t / 6), math.sin(t / 12), math.cos(t / 12))
    try:
        os.write(fd, line.encode())
    except OSError:
        break
    k += 1
"""


def start_tracker(kind: str, rate: float):
    if kind == "sim":
        return None, f"sim://1?rate={rate:g}", None
    master, slave = os.openpty()
    import tty

    tty.setraw(slave)
    p = subprocess.Popen([sys.executable, "-c", FEEDER, str(master), str(rate)], pass_fds=(master,))
    return p, f"serial://{os.ttyname(slave)}?format=csv", (master, slave)


def record(port: int, tracker_url: str, out: Path, duration: float | None, extra=()) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "scanmap", "record", "--camera", f"ifm://127.0.0.1:{port}", "--no-xmlrpc",
           "--tracker", tracker_url, "-o", str(out)]
    if duration:
        cmd += ["--duration", str(duration)]
    return subprocess.Popen(cmd + list(extra), env=ENV, cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)


def run_throughput(args) -> dict:
    from scanmap.session import open_session

    cam, port = start_camera(args.fps)
    trk, url, fds = start_tracker(args.tracker, args.rate)
    try:
        with tempfile.TemporaryDirectory() as td:
            out = Path(td) / "s"
            t0 = time.monotonic()
            p = record(port, url, out, args.duration)
            _, status, ru = os.wait4(p.pid, 0)
            wall = time.monotonic() - t0
            err = p.stderr.read()
            if status != 0:
                raise SystemExit(f"record failed ({status}):\n{err[-2000:]}")
            s = open_session(out)
            meta = s.meta
            n = len(s.frames)
            t = [f.t for f in s.frames]
            span = t[-1] - t[0] if n > 1 else 0.0
            poses = len(s.poses.t)
            ps = float(s.poses.t[-1] - s.poses.t[0]) if poses > 1 else 0.0
            import numpy as np

            dt = np.diff(t)
            res = {
                "duration_s": args.duration, "wall_s": round(wall, 2),
                "cpu_s": round(ru.ru_utime + ru.ru_stime, 2),
                "cpu_share_of_one_core": round((ru.ru_utime + ru.ru_stime) / wall, 3),
                "max_rss_mb": round(ru.ru_maxrss / 1024, 1),
                "frames": n, "frames_expected": int(round(span * args.fps)) + 1, "camera_fps": round((n - 1) / span, 2) if span else 0,
                "max_frame_interval_s": round(float(dt.max()), 3) if n > 2 else None,
                "dropped_frames": meta["recording"]["dropped_frames"],
                "tracker_samples": poses, "tracker_hz": round((poses - 1) / ps, 1) if ps else 0,
                "gaps": [g for d in s.devices.values() for g in d.get("gaps", [])],
                "disk_mb": round(sum(f.stat().st_size for f in out.rglob("*") if f.is_file()) / 1e6, 1),
                "tracker": args.tracker,
            }
            return res
    finally:
        _stop(cam, trk, fds)


def _has_frame(out: Path) -> bool:
    try:
        return (out / "frames.csv").read_text().count("\n") >= 2
    except OSError:
        return False


def run_kills(args) -> dict:
    import numpy as np

    from scanmap.cli import main
    from scanmap.session import open_session

    rng = np.random.default_rng(args.seed)
    cam, port = start_camera(args.fps)
    trk, url, fds = start_tracker(args.tracker, args.rate)
    lost = []
    try:
        with tempfile.TemporaryDirectory() as td:
            for rep in range(args.kill_reps):
                out = Path(td) / f"k{rep}"
                p = record(port, url, out, 600)
                end = time.monotonic() + 30
                while not _has_frame(out) and time.monotonic() < end:
                    time.sleep(0.02)
                time.sleep(float(rng.uniform(0.2, args.kill_max)))
                t_kill = time.monotonic()
                p.send_signal(signal.SIGKILL)
                p.wait()
                try:
                    s = open_session(out)
                except Exception as e:  # noqa: BLE001 - a failure to load is the result to report
                    lost.append({"rep": rep, "error": str(e), "info_rc": 2, "lost_frames_s": None, "lost_poses_s": None})
                    continue
                t0 = s.meta["clock"]["t0_monotonic"]
                lf = (t_kill - t0) - (s.frames[-1].t if s.frames else 0.0)
                lp = (t_kill - t0) - (float(s.poses.t[-1]) if len(s.poses.t) else 0.0)
                import contextlib
                import io

                with contextlib.redirect_stdout(io.StringIO()):
                    rc = main(["info", str(out)])
                lost.append({"rep": rep, "frames": len(s.frames), "lost_frames_s": round(lf, 3),
                             "lost_poses_s": round(lp, 3), "info_rc": rc})
    finally:
        _stop(cam, trk, fds)
    return {"kill_reps": lost, "all_load": all(x["info_rc"] == 0 for x in lost),
            "max_lost_s": max((max(x["lost_frames_s"], x["lost_poses_s"]) for x in lost if x["lost_frames_s"] is not None),
                              default=None)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=30.0, help="seconds to record (300 = the target)")
    ap.add_argument("--fps", type=float, default=25.0)
    ap.add_argument("--rate", type=float, default=250.0, help="tracker rate in Hz")
    ap.add_argument("--tracker", choices=["pty", "sim"], default="pty")
    ap.add_argument("--kill-reps", type=int, default=0, help="kill -9 repetitions instead of the throughput run")
    ap.add_argument("--kill-max", type=float, default=8.0, help="longest delay before a kill, seconds")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    sys.path.insert(0, str(ROOT))
    res = run_kills(args) if args.kill_reps else run_throughput(args)
    print(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
