"""Giving freed memory back to the system between the stages of a long reconstruction.

numpy's arrays of a 640 x 480 frame (1-4 MB) come from glibc's heap, not from mmap: glibc raises its
mmap threshold to the largest block freed so far (up to 32 MB), so after the first frames every
frame-sized array is a heap block. A stage that frees gigabytes of them (a merged panorama of
hundreds of frames, registration's clouds) leaves the pages in the heap's free lists, counted in
the process's resident set until malloc_trim hands them back (measured: 1.5 GB free in the heap,
0.01 GB mmapped, after the stitching of 400 frames). Trimming costs a walk over the free lists.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import functools


@functools.lru_cache(maxsize=1)
def _libc():
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        return libc if hasattr(libc, "malloc_trim") else None
    except OSError:
        return None


def trim_heap() -> bool:
    """Return the heap's free pages (every arena's) to the system; False where the C library is not
    glibc (nothing to do there: other allocators give back memory their own way)."""
    libc = _libc()
    if libc is None:
        return False
    libc.malloc_trim(0)
    return True
