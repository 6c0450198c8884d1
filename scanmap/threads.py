"""How many threads one session may use: every core of its machine, or its share of them when several
sessions run side by side on it (the workers of a batch).

Process-wide, like the thread pools it sizes: OpenCV's pool, the k-d tree queries and the
reconstruction's stage thread read :func:`available`. OpenMP and BLAS pools (Open3D, numpy) are sized
by ``OMP_NUM_THREADS`` / ``OPENBLAS_NUM_THREADS`` when the process starts, and a Dask nanny sets those
to 1, so that a session computes the same floats whatever the number of workers.
"""
from __future__ import annotations

import os

_share: int | None = None


def available() -> int:
    """Threads this process's stages and libraries may use (at least 1)."""
    return _share or os.cpu_count() or 1


def set_share(n: int | None) -> None:
    """Limit this process to ``n`` threads (None: every core). Two sessions side by side on two cores
    each with OpenCV's default pool of two threads ran ~20 % slower than with one thread each."""
    global _share
    if n is not None and n < 1:
        raise ValueError(f"a thread share must be at least 1, got {n}")
    _share = n
    import cv2

    cv2.setNumThreads(available())
