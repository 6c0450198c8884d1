"""Tolerant gzip reading: truncated streams and trailing garbage keep what was readable.

libsurvive's recordings and capture files are often cut short (a recorder killed mid-write) or
carry junk after the gzip member; Python's gzip module raises on both and loses everything.
"""
from __future__ import annotations

import zlib
from pathlib import Path
from typing import Iterator

_CHUNK = 1 << 14
GZIP_MAGIC = b"\x1f\x8b"


def iter_gzip_chunks(raw: bytes, problems: list[str] | None = None) -> Iterator[bytes]:
    """Yield decompressed chunks of every gzip member in `raw`, stopping quietly at damage.

    Appends a one-line description of any damage (truncation, corrupt data, trailing bytes)
    to `problems` when given.
    """
    pos = 0
    while pos < len(raw):
        if raw[pos:pos + 2] != GZIP_MAGIC:
            if problems is not None:
                problems.append(f"{len(raw) - pos} trailing bytes that are not gzip at offset {pos}")
            return
        d = zlib.decompressobj(wbits=31)
        end = pos
        for off in range(pos, len(raw), _CHUNK):
            piece = raw[off:off + _CHUNK]
            end = off + len(piece)
            saved = d.copy()
            try:
                out = d.decompress(piece)
            except zlib.error as e:
                # replay the damaged piece byte by byte to keep everything before the damage
                d = saved
                for i in range(len(piece)):
                    try:
                        out = d.decompress(piece[i:i + 1])
                    except zlib.error:
                        break
                    if out:
                        yield out
                if problems is not None:
                    problems.append(f"corrupt gzip data near compressed offset {off + i}: {e}")
                return
            if out:
                yield out
            if d.eof:
                break
        try:
            tail = d.flush()
        except zlib.error:
            tail = b""
        if tail:
            yield tail
        if not d.eof:
            if problems is not None:
                problems.append("gzip stream truncated (no end-of-stream marker)")
            return
        # unused_data holds what followed the member in the last piece fed
        new_pos = end - len(d.unused_data)
        if new_pos <= pos:
            return
        pos = new_pos


def read_gzip_tolerant(path: str | Path, problems: list[str] | None = None) -> bytes:
    """Whole decompressed content of a (possibly damaged) gzip file; plain files pass through."""
    raw = Path(path).read_bytes()
    if raw[:2] != GZIP_MAGIC:
        return raw
    return b"".join(iter_gzip_chunks(raw, problems))
