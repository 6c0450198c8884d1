"""Tolerant gzip reading: truncated streams and trailing garbage keep what was readable.

libsurvive's recordings and capture files are often cut short (a recorder killed mid-write) or
carry junk after the gzip member; Python's gzip module raises on both and loses everything.
"""
from __future__ import annotations

import re
import zlib
from pathlib import Path
from typing import Iterator

from scanmap.errors import ScanmapError
from scanmap.safeio import array_budget

_CHUNK = 1 << 14
GZIP_MAGIC = b"\x1f\x8b"
MAX_LINE = 1 << 20          # a CONFIG line is tens of KB; a longer "line" is damage or a bomb
_LINE = re.compile(rb"\S[^\n]*")      # a line from its first non-blank byte: linear, no backtracking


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


def read_gzip_tolerant(path: str | Path, problems: list[str] | None = None, max_bytes: int | None = None) -> bytes:
    """Whole decompressed content of a (possibly damaged) gzip file; plain files pass through.

    Content beyond ``max_bytes`` (default: the memory budget, scanmap.safeio.array_budget) raises
    ScanmapError: a few hundred KB of gzip can inflate to gigabytes."""
    raw = Path(path).read_bytes()
    if raw[:2] != GZIP_MAGIC:
        return raw
    limit = array_budget() if max_bytes is None else max_bytes
    out, n = [], 0
    for chunk in iter_gzip_chunks(raw, problems):
        n += len(chunk)
        if n > limit:
            raise ScanmapError(f"{path} decompresses to more than {limit >> 20} MiB (a gzip bomb?)")
        out.append(chunk)
    return b"".join(out)


class LineCounter:
    """Lines seen by :func:`iter_gzip_lines`, blank ones included (it skips those without yielding)."""

    def __init__(self) -> None:
        self.lines = 0
        self.too_long = 0


def iter_gzip_lines(path: str | Path, problems: list[str] | None = None, counter: LineCounter | None = None,
                    max_line: int = MAX_LINE) -> Iterator[str]:
    """The non-blank lines of a (possibly damaged, possibly plain) gzip text file, decoded as UTF-8 with
    replacement, read incrementally: memory stays at one decompressed piece whatever the file inflates to.

    Lines longer than ``max_line`` bytes are dropped (counted in ``counter.too_long``). A last line
    without a newline is kept only when the stream is intact (a cut stream ends mid-number)."""
    raw = Path(path).read_bytes()
    chunks = iter_gzip_chunks(raw, problems) if raw[:2] == GZIP_MAGIC else iter([raw])
    counter = counter if counter is not None else LineCounter()
    carry = b""
    skipping = False            # inside an overlong line: drop bytes up to its newline
    for chunk in chunks:
        end = chunk.rfind(b"\n")
        if end < 0:
            if not skipping:
                carry += chunk
                if len(carry) > max_line:
                    counter.too_long += 1
                    carry, skipping = b"", True
            continue
        if skipping:
            first = chunk.find(b"\n")
            counter.lines += 1
            block, skipping = chunk[first + 1:end + 1], False
        else:
            block = carry + chunk[:end + 1]
        carry = chunk[end + 1:]
        counter.lines += block.count(b"\n")
        # findall skips runs of blank lines in C: 400 MB of newlines is no Python loop
        for line in _LINE.findall(block):
            if len(line) > max_line:
                counter.too_long += 1
                continue
            yield line.decode("utf-8", errors="replace")
    if carry.strip() and not problems and not skipping:
        counter.lines += 1
        yield carry.decode("utf-8", errors="replace")
