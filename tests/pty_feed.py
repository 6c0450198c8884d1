"""A serial device on a pty for the record tests: a thread writes lines into the master side."""
from __future__ import annotations

import os
import threading
import time
from contextlib import contextmanager


@contextmanager
def pty_feeder(line, period_s: float = 0.01, count: int | None = None):
    """Yield the tty name of a pty whose other end receives ``line(k)`` (bytes) for k = 0, 1, ... every
    ``period_s`` until the block ends, or until ``count`` lines: then the device goes away (the master
    side is closed, as when a USB serial bridge is unplugged) while the reader still holds the port."""
    master, slave = os.openpty()
    stop = threading.Event()

    def feed():
        k = 0
        while not stop.is_set() and (count is None or k < count):
            os.write(master, line(k))
            k += 1
            time.sleep(period_s)
        os.close(master)
    th = threading.Thread(target=feed, daemon=True)
    th.start()
    try:
        yield os.ttyname(slave)
    finally:
        stop.set()
        th.join()
        os.close(slave)
