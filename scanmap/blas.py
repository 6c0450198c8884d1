"""The BLAS thread pools held to one thread while a reconstruction runs.

numpy, SciPy and OpenCV each load their own OpenBLAS, and each starts a pool of as many threads as
cores. The reconstruction's products are (n, 3) by (3, 3) and its decompositions are small, where a
second thread does not shorten the call, and OpenBLAS's idle workers spin before they sleep: on the
2-core bench machine the two extra pools burned 10 of the 49 s CPU of an 80-frame simulated
reconstruction, with the wall time no shorter (33.2 s with them, 30.5 s without; the outputs
byte-equal). Open3D's TBB pool is not BLAS and does shorten registration: it is left as it is.
"""
from __future__ import annotations

from contextlib import contextmanager
from typing import Iterator


@contextmanager
def one_blas_thread() -> Iterator[None]:
    """Every loaded BLAS pool at one thread inside the block, restored after it. SciPy's and OpenCV's
    libraries are loaded first, so that the limit reaches them (a library loaded later keeps its own)."""
    import cv2  # noqa: F401
    import scipy.linalg  # noqa: F401
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        yield
