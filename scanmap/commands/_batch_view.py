"""The batch's progress on stderr: sessions done / total and time left, beside each running session's stage."""
from __future__ import annotations

import sys
import threading
import time
from typing import Callable


def _duration(s: float) -> str:
    s = int(round(s))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


class BatchView:
    """``[3/8 done, 1 failed, ~1:20 left] cell-a: fusion 12/40 | cell-b: clouds 3/40``: rewritten in
    place on a terminal, else printed at most every ``interval`` seconds; one line per finished session.
    Stage updates arrive on the Dask client's thread, finished sessions on the caller's: one lock."""

    def __init__(self, total: int, quiet: bool, line: Callable[[dict], str], interval: float = 10.0):
        self.total, self.quiet, self.line, self.interval = total, quiet, line, interval
        self.done_n = self.failed = 0
        self.running: dict[str, str] = {}
        self.t0 = time.monotonic()
        self.last_print = 0.0
        self.tty = sys.stderr.isatty()
        self.lock = threading.Lock()
        self.shown = False

    def status(self) -> str:
        head = f"{self.done_n}/{self.total} done"
        if self.failed:
            head += f", {self.failed} failed"
        if self.done_n:
            # throughput so far: it already counts how many sessions run at once
            left = (time.monotonic() - self.t0) / self.done_n * (self.total - self.done_n)
            head += f", ~{_duration(left)} left"
        return f"[{head}] " + " | ".join(f"{n}: {s}" for n, s in sorted(self.running.items()))

    def _show(self, force: bool = False) -> None:
        now = time.monotonic()
        if self.tty:
            print("\r" + self.status() + "\x1b[K", end="", file=sys.stderr, flush=True)
            self.shown = True
        elif force or now - self.last_print >= self.interval:
            print(self.status(), file=sys.stderr, flush=True)
            self.last_print = now

    def _clear(self) -> None:
        if self.tty and self.shown:
            print("\r\x1b[K", end="", file=sys.stderr)
            self.shown = False

    def stage(self, name: str, stage: str, i: int, n: int) -> None:
        if self.quiet:
            return
        with self.lock:
            self.running[name] = f"{stage} {i}/{n}"
            self._show()

    def done(self, rec: dict) -> None:
        with self.lock:
            self.running.pop(rec["name"], None)
            self.done_n += 1
            self._clear()
            for w in rec["warnings"]:
                print(f"warning: {w}", file=sys.stderr)
            retried = f" (after {rec['attempts']} attempts)" if rec["attempts"] > 1 else ""
            if rec["status"] == "ok":
                if not self.quiet:
                    print(self.line(rec) + retried, file=sys.stderr)
            else:
                self.failed += 1
                print(f"error: {rec['source']}: {rec['error']}{retried}", file=sys.stderr)
            if not self.quiet and self.done_n < self.total:
                self._show(force=True)

    def close(self, summary: dict, index: str) -> None:
        with self.lock:
            self._clear()
            retried = f", {summary['retried']} retried" if summary["retried"] else ""
            failed = f"{summary['failed']} of {summary['total']} sessions failed" if summary["failed"] else \
                f"{summary['total']} sessions reconstructed"
            print(f"{failed}{retried} in {_duration(summary['seconds'])} on {summary['workers']} workers -> {index}",
                  file=sys.stderr)
