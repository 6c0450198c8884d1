"""`scanmap record` in a subprocess: kill -9 at random moments (x5) and Ctrl-C."""
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from scanmap.cli import main
from scanmap.session import open_session

ROOT = Path(__file__).resolve().parents[1]


def _has_frame(out: Path) -> bool:
    try:
        return (out / "frames.csv").read_text().count("\n") >= 2
    except OSError:
        return False


def _kill_once(out: Path, delay: float) -> tuple[float, float]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    p = subprocess.Popen([sys.executable, "-m", "scanmap", "record", "--camera", "sim", "--tracker", "sim",
                          "-o", str(out), "--duration", "60"], env=env, cwd=ROOT,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    # wait for recording to start (frames.csv exists), then kill at a random moment
    t_end = time.monotonic() + 30
    # recording has begun once the first frame row is on disk (before that the folder holds only
    # session.json and a header, which open_session rightly calls "no usable frames")
    while not _has_frame(out) and time.monotonic() < t_end:
        time.sleep(0.02)
    time.sleep(delay)
    t_kill = time.monotonic()
    p.send_signal(signal.SIGKILL)
    p.wait()
    return t_kill, time.monotonic()


def test_kill_9_leaves_loadable_session_losing_at_most_a_second(tmp_path):
    rng = np.random.default_rng(5)
    for rep in range(5):
        out = tmp_path / f"k{rep}"
        delay = float(rng.uniform(0.05, 2.5))
        t_kill, _ = _kill_once(out, delay)
        s = open_session(out)                     # must load
        t0 = s.meta["clock"]["t0_monotonic"]
        lost_frames = (t_kill - t0) - s.frames[-1].t
        lost_poses = (t_kill - t0) - s.poses.t[-1]
        assert lost_frames < 1.0, (rep, delay, lost_frames)
        assert lost_poses < 1.0, (rep, delay, lost_poses)
        assert main(["info", str(out)]) == 0


def test_ctrl_c_ends_cleanly(tmp_path):
    out = tmp_path / "c"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    p = subprocess.Popen([sys.executable, "-m", "scanmap", "record", "--camera", "sim", "--tracker", "sim",
                          "-o", str(out)], env=env, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    end = time.monotonic() + 30
    while not (out / "frames.csv").exists() and time.monotonic() < end:
        time.sleep(0.05)
    time.sleep(1.0)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=20)
    assert p.returncode == 0, err
    assert "(interrupted)" in err and "Traceback" not in err
    s = open_session(out)
    assert s.meta["recording"]["complete"] is True and len(s.frames) >= 10
