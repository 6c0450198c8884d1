"""Peak memory of one reconstruction, and what holds it: a sampler thread logs every few seconds.

Runs ``pipelines.reconstruct.reconstruct`` (default config) on SESSION into OUT in this process and
writes LOG, one JSON line per sample: VmRSS and VmHWM (GiB), glibc's heap (``mallinfo2``: bytes in use,
free in the heap's lists but resident or not, mmapped), the frame cache's bytes, the stage the progress
callback last named (stages that report no progress keep the previous name: read them off the
timings), and the thread count (2 + the stitching thread while it runs). Prints the peak (getrusage),
CPU (user + sys) and the stage timings. The issue's target: 400 frames of 640 x 480 below 4 GB
(``bench/bench_reconstruct.py --tum-frames 400`` makes such a session from the TUM slice).

    PYTHONPATH=. python bench/bench_memory.py SESSION OUT LOG [--every 5]
"""
from __future__ import annotations

import argparse
import ctypes
import json
import resource
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


class _MallInfo2(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                                 "fsmblks", "uordblks", "fordblks", "keepcost")]


def _status_gib() -> dict:
    out = {}
    for line in open("/proc/self/status"):
        if line.startswith(("VmRSS", "VmHWM")):
            out[line.split(":")[0]] = round(int(line.split()[1]) / 2 ** 20, 3)
    return out


def _sampler(log, state: dict, every: float) -> None:
    libc = ctypes.CDLL("libc.so.6")
    libc.mallinfo2.restype = _MallInfo2
    t0 = time.time()
    while True:
        m = libc.mallinfo2()
        s = state.get("session")
        cache = s.frame_cache.bytes if s is not None and s.frame_cache is not None else 0
        log.write(json.dumps({"t": round(time.time() - t0, 1), "stage": state["stage"],
                              "stitch": state["stitch"], **_status_gib(),
                              "heap_used": round(m.uordblks / 2 ** 30, 3), "heap_free": round(m.fordblks / 2 ** 30, 3),
                              "mmapped": round(m.hblkhd / 2 ** 30, 3), "frame_cache": round(cache / 2 ** 30, 3),
                              "threads": threading.active_count()}) + "\n")
        log.flush()
        time.sleep(every)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("session")
    ap.add_argument("out")
    ap.add_argument("log")
    ap.add_argument("--every", type=float, default=5.0, help="seconds between samples")
    ap.add_argument("--workers", type=int, default=0, help="reconstruct.workers (1: stitching after the other stages)")
    a = ap.parse_args()
    import pipelines.reconstruct as rec
    import pipelines.stitching.run as stitch_run
    from scanmap.config import Config
    from scanmap.session import open_session

    state = {"stage": "start", "session": None, "stitch": ""}
    select = rec.select_frames

    def selected(session, cfg):         # the reconstruction's own view holds the frame cache
        state["session"] = select(session, cfg)
        return state["session"]

    rec.select_frames = selected
    merge = stitch_run._merge_groups

    def merging(*args, **kw):           # the stitching thread's merged-panorama phase, in the log
        state["stitch"] = "merging"
        try:
            return merge(*args, **kw)
        finally:
            state["stitch"] = "merged"

    stitch_run._merge_groups = merging
    log = open(a.log, "w")
    threading.Thread(target=_sampler, args=(log, state, a.every), daemon=True).start()
    t = time.time()
    cfg = Config()
    cfg.reconstruct.workers = a.workers
    res = rec.reconstruct(open_session(a.session), cfg, a.out, lambda stage, i, n: state.update(stage=stage))
    ru = resource.getrusage(resource.RUSAGE_SELF)
    print(json.dumps({"wall_s": time.time() - t, "cpu_s": ru.ru_utime + ru.ru_stime, "peak_rss_gib": ru.ru_maxrss / 2 ** 20,
                      "timings_s": res.report["timings_s"]}))


if __name__ == "__main__":
    main()
