"""Vectorised reading of a block of libsurvive text lines (`<seconds> <device> <op> <fields...>`).

The line-by-line reader (`rec.RecBuilder.line`) costs about 10 us a line in Python; recordings
hold 50k-250k lines for 15 s of data. Here a block of lines is split into tokens with numpy on its
bytes, the lines are grouped by (device, op) through a hash of their first two tokens, and the
numbers of every table in the block are converted at once (`_decimals`). Lines this path is
not sure to read exactly as the reference does (bytes outside printable ASCII, long device or op
names, configs, options, base-station poses, a number numpy cannot read) go through
`RecBuilder.line`, so the result is that of the line-by-line reader.
"""
from __future__ import annotations

import warnings

import numpy as np

from .recformat import NUMERIC_OPS, special, table_key

_KEY = 24                                     # bytes of a device or op name the hash covers
_MIX = np.array([0x9E3779B97F4A7C15, 0xC2B2AE3D27D4EB4F, 0x165667B19E3779F9, 0x27D4EB2F165667C5,
                 0x94D049BB133111EB, 0xBF58476D1CE4E5B9], np.uint64)


class _Work:
    """Per-byte work arrays kept from block to block. Fresh ones (about 13 MB a 240 kB block) were
    handed back to the system on free and page-faulted in again for the next block: half the reading's
    CPU time (haagh 0.43 of 0.59 s in `_Tokens`, most of it system time)."""

    def __init__(self) -> None:
        self.n = -1

    def views(self, n: int) -> "_Work":
        if n > self.n:
            m = int(n * 1.25) + 64
            self.u8, self.b1, self.b2 = np.empty(m, np.uint8), np.empty(m + 2, bool), np.empty(m + 1, bool)
            self.i1, self.i2, self.i3 = np.empty(m, np.int32), np.empty(m, np.int32), np.empty(m, np.int32)
            self.f8 = np.empty(m, np.float64)
            self.n = m
        return self


class _Tokens:
    """Token boundaries of a block: start/stop (k,) byte offsets, line (k,), per line: first token, count."""

    def __init__(self, a: np.ndarray, work: _Work | None = None):
        self.a = a
        n = len(a)
        w = (work or _Work()).views(n)
        self.nl = np.flatnonzero(np.equal(a, 10, out=w.b2[:n]))
        # the whitespace bytes.split() and str.split() agree on: space, \t \n \v \f \r;
        # kept with a whitespace byte on either side, so token edges are where it changes
        wsp = w.b1[:n + 2]
        wsp[0] = wsp[n + 1] = True
        ws = wsp[1:n + 1]
        np.less(np.subtract(a, np.uint8(9), out=w.u8[:n]), 5, out=ws)
        np.logical_or(ws, np.equal(a, 32, out=w.b2[:n]), out=ws)
        self.start = np.flatnonzero(np.greater(wsp[:-1], wsp[1:], out=w.b2[:n + 1]))   # whitespace -> token
        self.stop = np.flatnonzero(np.less(wsp[:-1], wsp[1:], out=w.b2[:n + 1]))       # token -> whitespace (exclusive end)
        self.line = np.searchsorted(self.nl, self.start)  # (a token never starts on a newline)
        self.ntok = np.bincount(self.line, minlength=len(self.nl))
        self.first = np.cumsum(self.ntok) - self.ntok
        # lines with bytes str.split() may read otherwise (control characters such as \x1c are
        # whitespace to it, UTF-8 is decoded first) or np.fromstring would stop at (NUL)
        odd = np.greater(np.subtract(a, np.uint8(32), out=w.u8[:n]), 94, out=w.b2[:n])
        odd &= ~ws
        self.odd = np.zeros(len(self.nl), bool)
        if odd.any():
            self.odd[np.searchsorted(self.nl, np.flatnonzero(odd))] = True
        self.vals, self.ok = _decimals(a, self.start, self.stop, w)

    def fixed(self, tok: np.ndarray) -> np.ndarray:
        """(n, _KEY) uint8: the first _KEY bytes of tokens `tok`, zero-padded."""
        idx = self.start[tok][:, None] + np.arange(_KEY)
        inside = idx < self.stop[tok][:, None]
        return np.where(inside, self.a[np.minimum(idx, len(self.a) - 1)], 0).astype(np.uint8)

    def text(self, tok: int) -> str:
        return self.a[self.start[tok]:self.stop[tok]].tobytes().decode("ascii")


def _groups(tk: _Tokens, lines: np.ndarray) -> tuple[list[np.ndarray], np.ndarray]:
    """Lines (indices) grouped by their (device, op) tokens, and the lines the hash could not place."""
    f = tk.first[lines]
    dev, op = f + 1, f + 2
    short = (tk.stop[dev] - tk.start[dev] <= _KEY) & (tk.stop[op] - tk.start[op] <= _KEY)
    odd = lines[~short]
    lines, dev, op = lines[short], dev[short], op[short]
    if not len(lines):
        return [], odd
    words = np.concatenate([tk.fixed(dev), tk.fixed(op)], axis=1).view(np.uint64)
    h = (words * _MIX).sum(axis=1)
    _, rep, inv = np.unique(h, return_index=True, return_inverse=True)
    same = np.all(words == words[rep[inv]], axis=1)          # a hash collision goes the slow way
    inv = inv.ravel()
    order = np.argsort(inv[same], kind="stable")
    ok = lines[same][order]
    cuts = np.flatnonzero(np.diff(inv[same][order])) + 1
    return np.split(ok, cuts), np.concatenate([odd, lines[~same]])


def _parse(buf: np.ndarray) -> np.ndarray | None:
    """Space-separated numbers of `buf` (bytes as uint8), or None if one is not a number."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            return np.fromstring(buf.tobytes(), dtype=np.float64, sep=" ")
    except (ValueError, DeprecationWarning):
        return None


class _Table:
    """The tokens one group of lines contributes: the time and the numeric fields of each line."""

    def __init__(self, tk: _Tokens, key, lines: np.ndarray, ncol: int, pad: bool):
        nv = tk.ntok[lines] - 3
        ok = (nv >= ncol) | (pad & (nv >= 8))
        self.n_bad = int((~ok).sum())
        self.key, self.lines, self.ncol = key, lines[ok], ncol
        use = np.minimum(nv[ok], ncol)
        c = np.arange(ncol + 1)
        self.valid = c[None, :] <= use[:, None]
        tok = tk.first[self.lines][:, None] + np.where(c == 0, 0, c + 2)[None, :]
        self.tok = tok[self.valid]


def _ranges(a: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(the byte ranges [lo, hi) of `a` (uint8) one after the other, the end offset of each in it)."""
    ln = hi - lo
    ends = np.cumsum(ln)
    src = np.repeat(lo - (ends - ln), ln) + np.arange(int(ends[-1]) if len(ends) else 0)
    return a[src], ends


def _gather(tk: _Tokens, tok: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(bytes of tokens `tok`, each followed by a space, as uint8; offset past each token's space)."""
    buf, ends = _ranges(tk.a, tk.start[tok], tk.stop[tok] + 1)
    buf[ends - 1] = 32
    return buf, ends


_P10F = 10.0 ** np.arange(23)


def _decimals(a: np.ndarray, start: np.ndarray, stop: np.ndarray, work: _Work | None = None
              ) -> tuple[np.ndarray, np.ndarray]:
    """(values (k,), ok (k,) bool) of the tokens [start, stop) of `a` that are plain decimals
    ([+-]digits[.digits], at most 15 digits): the integer of the digits over a power of ten, both exact
    in float64, so the one rounding of the division gives the correctly rounded value, bit for bit
    what float() and np.fromstring give. Other tokens (exponents, nan, long digit strings, names,
    garbage) are not ok. Tokens are separated by whitespace (no digits, no dots), so the sums from one
    start to the next are the token's own."""
    if not len(start):
        return np.zeros(0), np.zeros(0, bool)
    n = len(a)
    w = (work or _Work()).views(n)
    dig = np.subtract(a, np.uint8(48), out=w.u8[:n])
    is_d = np.less(dig, 10, out=w.b1[:n])
    cd = np.cumsum(is_d, dtype=np.int32, out=w.i1[:n])    # (int32: a bool cumsum to int64 is 5x slower)
    # digits after each byte in its token: the digit count at the token's last byte, carried back
    # over the token (a running minimum from the right: the counts only grow)
    last = w.i2[:n]
    last.fill(np.iinfo(np.int32).max)
    last[stop - 1] = cd[stop - 1]
    after = w.i3[:n]
    np.minimum.accumulate(last[::-1], out=after[::-1])
    np.subtract(after, cd, out=after)
    np.minimum(after, 22, out=after)
    np.multiply(dig, is_d, out=dig)
    f = np.take(_P10F, after, out=w.f8[:n])
    mant = np.add.reduceat(np.multiply(f, dig, out=f), start)    # exact below 2^53

    ndig = cd[stop - 1] - cd[start] + is_d[start]
    is_dot = np.equal(a, 46, out=w.b2[:n])
    ndot = np.add.reduceat(is_dot, start, dtype=np.int32)
    first = a[start]
    sign = (first == 45) | (first == 43)
    ok = (stop - start == ndig + ndot + sign) & (ndot <= 1) & (ndig >= 1) & (ndig <= 15)
    # digits after the dot: the digits after the (one) dot byte
    frac = np.add.reduceat(np.multiply(after, is_dot, out=last), start)
    frac[~(ok & (ndot == 1))] = 0
    val = mant / _P10F[frac]
    return np.where(first == 45, -val, val), ok


def _convert(tk: _Tokens, tables: list[_Table], out, base: int) -> None:
    """The rows of each table from the block's decimals; tokens that are not plain decimals through
    np.fromstring (as the reference reads them), a table with one it cannot read line by line."""
    for t in tables:
        if not len(t.tok):
            continue
        v = tk.vals[t.tok]
        odd = ~tk.ok[t.tok]
        if odd.any():
            p = _parse(_gather(tk, t.tok[odd])[0])
            if p is None or len(p) != odd.sum():
                _by_line(tk, t, out, base)
                continue
            v[odd] = p
        if t.key is None:
            continue                                  # times of lines without a table: all numbers
        rows = np.zeros(t.valid.shape)
        rows[t.valid] = v
        out.add_rows(t.key, base + t.lines, rows)


def _by_line(tk: _Tokens, t: _Table, out, base: int) -> None:
    """A table with a field numpy could not read: each line converted as the reference does."""
    lineno, rows = [], []
    for i, line in enumerate(t.lines):
        f = tk.first[line]
        fields = [tk.text(f)] + [tk.text(f + 3 + k) for k in range(int(t.valid[i].sum()) - 1)]
        try:
            vals = [float(x) for x in fields]
        except ValueError:
            out.bad += 1
            continue
        if t.key is not None:
            lineno.append(base + line)
            rows.append(vals + [0.0] * (t.ncol + 1 - len(vals)))
    if rows:
        out.add_rows(t.key, np.array(lineno), np.array(rows))


def scan_block(block: bytes, out, max_line: int) -> int:
    """Add a block of whole lines (each ending in a newline, but perhaps the last) to `out` (a rec.RecBuilder).

    Returns the number of lines over `max_line` bytes, which are skipped.
    """
    if not block.endswith(b"\n"):
        block += b"\n"
    if out.work is None:
        out.work = _Work()
    tk = _Tokens(np.frombuffer(block, np.uint8), out.work)
    base = out.lines
    out.lines += len(tk.nl)
    if not len(tk.start):
        return 0
    has = tk.ntok > 0
    first = np.minimum(tk.first, len(tk.start) - 1)
    long = has & (tk.nl - tk.start[first] > max_line)
    odd = tk.odd
    use = has & ~long
    short = use & ~odd & (tk.ntok < 3)
    out.bad += int(short.sum())
    groups, slow = _groups(tk, np.flatnonzero(use & ~odd & (tk.ntok >= 3)))
    slow = [slow, np.flatnonzero(use & odd)]
    tables = []
    for lines in groups:
        f = tk.first[lines[0]]
        dev, op = tk.text(f + 1), tk.text(f + 2)
        if special(dev, op):
            slow.append(lines)              # (counted there)
            continue
        out.count(dev, op, len(lines))
        cols = NUMERIC_OPS.get(op)
        t = _Table(tk, table_key(dev, op) if cols else None, lines, len(cols) if cols else 0, op in ("i", "I"))
        out.bad += t.n_bad
        tables.append(t)
    _convert(tk, tables, out, base)
    for line in np.sort(np.concatenate(slow)):
        f = tk.first[line]
        out.line(block[tk.start[f]:tk.nl[line]].decode("utf-8", errors="replace"), base + int(line))
    return int(long.sum())
