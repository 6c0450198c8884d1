"""Tolerant, incremental gzip reading: truncated streams and trailing garbage keep what was readable.

libsurvive's recordings and capture files are often cut short (a recorder killed mid-write) or
carry junk after the gzip member; Python's gzip module raises on both and loses everything.
Files are read piece by piece and decompressed into bounded pieces, so memory stays the same
whatever a file holds or inflates to (a gzip bomb, a long capture).
"""
from __future__ import annotations

import re
import zlib
from pathlib import Path
from typing import BinaryIO, Iterator

from scanmap.errors import ScanmapError
from scanmap.safeio import array_budget

_PIECE = 1 << 16            # compressed bytes read at a time
BLOCK = 1 << 19             # at most this many decompressed bytes handed on at a time
GZIP_MAGIC = b"\x1f\x8b"
MAX_LINE = 1 << 20          # a CONFIG line is tens of KB; a longer "line" is damage or a bomb
_LINE = re.compile(rb"\S[^\n]*")      # a line from its first non-blank byte: linear, no backtracking


def _pieces(src: bytes | BinaryIO) -> Iterator[bytes]:
    if isinstance(src, (bytes, bytearray, memoryview)):
        view = memoryview(src)
        for off in range(0, len(view), _PIECE):
            yield bytes(view[off:off + _PIECE])
        return
    while True:
        piece = src.read(_PIECE)
        if not piece:
            return
        yield piece


def _replay(d, data: bytes, off: int, err: zlib.error, warn) -> Iterator[bytes]:
    """Feed a damaged piece byte by byte to keep everything decodable before the damage."""
    i = 0
    for i in range(len(data)):
        try:
            out = d.decompress(data[i:i + 1])
        except zlib.error:
            break
        if out:
            yield out
    warn(f"corrupt gzip data near compressed offset {off + i}: {err}")


def _member(d, data: bytes, pieces: Iterator[bytes], off: int, warn, out_max: int):
    """Decompress one gzip member from `data` on; yields output pieces, returns (rest after it, offset)
    or None when the stream ends (truncated, damaged) inside the member."""
    while True:
        saved = d.copy()
        try:
            out = d.decompress(data, out_max)
        except zlib.error as e:
            yield from _replay(saved, data, off, e, warn)
            return None
        if out:
            yield out
        if d.eof:
            return d.unused_data, off + len(data) - len(d.unused_data)
        off += len(data) - len(d.unconsumed_tail)
        data = d.unconsumed_tail
        if not data:
            data = next(pieces, None)
            if data is None:
                try:
                    tail = d.flush()
                except zlib.error:
                    tail = b""
                if tail:
                    yield tail
                if not d.eof:
                    warn("gzip stream truncated (no end-of-stream marker)")
                return None


def iter_gzip_chunks(src: bytes | BinaryIO, problems: list[str] | None = None,
                     out_max: int = BLOCK) -> Iterator[bytes]:
    """Decompressed pieces (each at most `out_max` bytes) of every gzip member in `src` (bytes, or a
    binary file read piece by piece), stopping quietly at damage.

    Appends a one-line description of any damage (truncation, corrupt data, trailing bytes)
    to `problems` when given.
    """
    warn = problems.append if problems is not None else (lambda m: None)
    pieces = _pieces(src)
    buf, off = b"", 0
    while True:
        while len(buf) < 2:
            more = next(pieces, None)
            if more is None:
                break
            buf += more
        if not buf:
            return
        if buf[:2] != GZIP_MAGIC:
            rest = len(buf) + sum(len(p) for p in pieces)
            warn(f"{rest} trailing bytes that are not gzip at offset {off}")
            return
        end = yield from _member(zlib.decompressobj(wbits=31), buf, pieces, off, warn, out_max)
        if end is None:
            return
        buf, off = end


def iter_file_chunks(path: str | Path, problems: list[str] | None = None, counter: "LineCounter | None" = None
                     ) -> Iterator[bytes]:
    """Decompressed pieces of a gzip file, or the pieces of a plain one, read incrementally; `counter.file`
    is the open file (its `tell()` the share of the file read, for progress)."""
    with open(path, "rb") as f:
        if counter is not None:
            counter.file = f
        head = f.read(2)
        f.seek(0)
        if head == GZIP_MAGIC:
            yield from iter_gzip_chunks(f, problems)
            return
        while True:
            piece = f.read(BLOCK)
            if not piece:
                return
            yield piece


def read_gzip_tolerant(path: str | Path, problems: list[str] | None = None, max_bytes: int | None = None) -> bytes:
    """Whole decompressed content of a (possibly damaged) gzip file; plain files pass through.

    Content beyond ``max_bytes`` (default: the memory budget, scanmap.safeio.array_budget) raises
    ScanmapError: a few hundred KB of gzip can inflate to gigabytes. The readers of recordings and
    captures do not hold files whole (`iter_file_chunks`); this is for tests and small files."""
    limit = array_budget() if max_bytes is None else max_bytes
    out, n = [], 0
    for chunk in iter_file_chunks(path, problems):
        n += len(chunk)
        if n > limit:
            raise ScanmapError(f"{path} decompresses to more than {limit >> 20} MiB (a gzip bomb?)")
        out.append(chunk)
    return b"".join(out)


class LineCounter:
    """Lines seen by :func:`iter_line_blocks`, blank ones included (its consumers skip those)."""

    def __init__(self) -> None:
        self.lines = 0
        self.too_long = 0
        self.file = None        # the file being read (iter_file_chunks)


def iter_line_blocks(path: str | Path, problems: list[str] | None = None, counter: LineCounter | None = None,
                     max_line: int = MAX_LINE) -> Iterator[bytes]:
    """Blocks of whole lines (bytes, each ending in a newline but the last) of a (possibly damaged,
    possibly plain) gzip text file, read incrementally: memory stays at about one block.

    Bytes of a line longer than ``max_line`` that has no end within reach are dropped (counted in
    ``counter.too_long``); consumers drop the other overlong lines a block may hold. A last line
    without a newline is kept only when the stream is intact (a cut stream ends mid-number)."""
    counter = counter if counter is not None else LineCounter()
    carry = b""
    skipping = False            # inside an overlong line: drop bytes up to its newline
    for chunk in iter_file_chunks(path, problems, counter):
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
        yield block
    if carry.strip() and not problems and not skipping:
        counter.lines += 1
        yield carry


def iter_gzip_lines(path: str | Path, problems: list[str] | None = None, counter: LineCounter | None = None,
                    max_line: int = MAX_LINE) -> Iterator[str]:
    """The non-blank lines of a (possibly damaged, possibly plain) gzip text file, decoded as UTF-8 with
    replacement, read incrementally (`iter_line_blocks`); lines over ``max_line`` bytes are dropped."""
    counter = counter if counter is not None else LineCounter()
    for block in iter_line_blocks(path, problems, counter, max_line):
        # findall skips runs of blank lines in C: 400 MB of newlines is no Python loop
        for line in _LINE.findall(block):
            if len(line) > max_line:
                counter.too_long += 1
                continue
            yield line.decode("utf-8", errors="replace")
