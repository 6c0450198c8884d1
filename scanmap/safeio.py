"""Reading input that may be hostile: JSON, TOML and numbers from files nobody checked.

Every parser of the project reads files and packets written by devices, crashed recorders or people.
Python's decoders raise more than their own decode error on such input: a 5000-digit integer is a
``ValueError`` (the int-to-str digit limit), deep nesting a ``RecursionError``, bytes that are not UTF-8
a ``UnicodeDecodeError``, a path that is a directory or a symlink loop an ``OSError``, and ``float()`` of
a huge integer an ``OverflowError``. The helpers here turn all of them into the caller's
:class:`~scanmap.errors.ScanmapError` subclass with a one-line message naming the input, so call sites
need one call instead of five ``except`` clauses. They also hold the memory budget that array
allocations sized by input are checked against before they are made.
"""
from __future__ import annotations

import json
import math
import os
import struct
import sys
from pathlib import Path
from typing import Any

from scanmap.errors import ScanmapError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

#: bytes one array sized by input may take (override with the environment variable SCANMAP_MAX_ARRAY_BYTES)
DEFAULT_ARRAY_BUDGET = 1 << 30
#: a position farther than this (m) from its frame's origin is a corrupt value, not a place in a robot cell
MAX_COORD_M = 1e6
#: one decoded image may take this many bytes (a 4096 x 4096 16-bit depth image is 32 MiB)
MAX_IMAGE_BYTES = 256 << 20
#: a text file read whole larger than this is refused (JSON metadata, configs, calibrations are small)
MAX_TEXT_BYTES = 64 << 20

# what json/tomllib raise besides their own decode error on hostile input
_DECODE_ERRORS = (ValueError, RecursionError, UnicodeDecodeError, TypeError)
_TYPE_NAMES = {dict: "an object", list: "a list", str: "a string", float: "a number", int: "an integer"}


def _type_name(typ) -> str:
    if isinstance(typ, tuple):
        return " or ".join(_type_name(t) for t in typ)
    return _TYPE_NAMES.get(typ, typ.__name__)


def _check_type(value, expect, what: str, error: type[ScanmapError]):
    if expect is not None and not isinstance(value, expect):
        raise error(f"{what} must be {_type_name(expect)}, got {type(value).__name__}")
    return value


def read_bytes(path: str | Path, what: str | None = None, error: type[ScanmapError] = ScanmapError,
               max_bytes: int = MAX_TEXT_BYTES, head: bool = False) -> bytes:
    """The bytes of a file; a missing file, a directory, a symlink loop, an unreadable or oversized file
    raise ``error`` naming it. ``head``: the first ``max_bytes`` only, whatever the file's size."""
    p = Path(path)
    what = what or str(p)
    try:
        with open(p, "rb") as f:
            data = _read_at_most(f, max_bytes + 1)
    except FileNotFoundError:
        raise error(f"{what} does not exist") from None
    except IsADirectoryError:
        raise error(f"{what} is a directory, not a file") from None
    except OSError as exc:
        raise error(f"cannot read {what}: {exc.strerror or exc}") from None
    if head:
        return data[:max_bytes]
    if len(data) > max_bytes:
        raise error(f"{what} is larger than {max_bytes >> 20} MiB; refusing to read it whole")
    return data


def _read_at_most(f, n: int, chunk: int = 1 << 16) -> bytes:
    """Up to ``n`` bytes of ``f``, in chunks: ``f.read(n)`` allocates all ``n`` bytes before reading (a
    64 MiB limit cost 64 MiB for every 1 KB JSON file)."""
    parts, total = [], 0
    while total < n:
        b = f.read(min(chunk, n - total))
        if not b:
            break
        parts.append(b)
        total += len(b)
    return b"".join(parts)


def is_file(path: str | Path) -> bool:
    """``Path.is_file()`` that answers False instead of raising for a name too long for the file
    system, a symlink loop or a directory that cannot be searched (names come from listings in files)."""
    try:
        return Path(path).is_file()
    except (OSError, ValueError):
        return False


def read_text(path: str | Path, what: str | None = None, error: type[ScanmapError] = ScanmapError,
              max_bytes: int = MAX_TEXT_BYTES) -> str:
    """A UTF-8 text file (a BOM is dropped); binary or UTF-16 content raises ``error``."""
    what = what or str(path)
    data = read_bytes(path, what, error, max_bytes)
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise error(f"{what} is not UTF-8 text (byte {exc.start}: {data[exc.start:exc.start + 1]!r})") from None


def _decode(parse, decode_error, kind: str, text, what: str, error: type[ScanmapError]):
    try:
        return parse(text)
    except decode_error as exc:
        raise error(f"{what} is not valid {kind}: {exc}") from None
    except RecursionError:
        raise error(f"{what} is nested too deeply") from None
    except _DECODE_ERRORS as exc:
        raise error(f"{what} is not valid {kind}: {_short(exc)}") from None


def loads_json(text: str | bytes, what: str = "JSON", expect=None, error: type[ScanmapError] = ScanmapError) -> Any:
    """Parse JSON text; any decode failure (syntax, huge integers, deep nesting, bad UTF-8) and, with
    ``expect`` (a type or tuple of types), a top-level value of another type raise ``error``."""
    value = _decode(json.loads, json.JSONDecodeError, "JSON", text, what, error)
    return _check_type(value, expect, what, error)


def read_json(path: str | Path, what: str | None = None, expect=dict, error: type[ScanmapError] = ScanmapError) -> Any:
    """:func:`loads_json` of a file read with :func:`read_text`."""
    what = what or str(path)
    return loads_json(read_text(path, what, error), what, expect, error)


def loads_toml(text: str, what: str = "TOML", error: type[ScanmapError] = ScanmapError) -> dict:
    """Parse TOML text; syntax errors, huge integers and deep nesting raise ``error``."""
    return _decode(tomllib.loads, tomllib.TOMLDecodeError, "TOML", text, what, error)


def read_toml(path: str | Path, what: str | None = None, error: type[ScanmapError] = ScanmapError) -> dict:
    """:func:`loads_toml` of a file read with :func:`read_text`."""
    what = what or str(path)
    return loads_toml(read_text(path, what, error), what, error)


def _short(exc: BaseException, n: int = 120) -> str:
    msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    return msg if len(msg) <= n else msg[:n] + "..."


# ----------------------------------------------------------------------------------------- numbers

def finite_float(value, what: str, lo: float | None = None, hi: float | None = None,
                 error: type[ScanmapError] = ScanmapError) -> float:
    """``float(value)`` that is finite and within ``[lo, hi]``; anything else (a string, inf, NaN, an
    integer too large for a float, a bool) raises ``error`` naming ``what``."""
    if isinstance(value, bool):
        raise error(f"{what} = {value!r} must be a number")
    try:
        x = float(value)
    except OverflowError:
        raise error(f"{what} = {_clip_repr(value)} is too large") from None
    except (TypeError, ValueError):
        raise error(f"{what} = {_clip_repr(value)} is not a number") from None
    if not math.isfinite(x):
        raise error(f"{what} = {x} must be finite")
    if (lo is not None and x < lo) or (hi is not None and x > hi):
        raise error(f"{what} = {x:g} is outside [{_bound(lo, '-inf')}, {_bound(hi)}]")
    return x


def bounded_int(value, what: str, lo: int | None = None, hi: int | None = None,
                error: type[ScanmapError] = ScanmapError) -> int:
    """``int(value)`` of an integer (or an integral float) within ``[lo, hi]``; else ``error``."""
    if isinstance(value, bool):
        raise error(f"{what} = {value!r} must be an integer")
    try:
        if isinstance(value, float):
            if not value.is_integer():
                raise ValueError
        x = int(value)
    except (OverflowError, TypeError, ValueError):
        raise error(f"{what} = {_clip_repr(value)} is not an integer") from None
    if (lo is not None and x < lo) or (hi is not None and x > hi):
        raise error(f"{what} = {_clip_repr(x)} is outside [{_bound(lo, '-inf')}, {_bound(hi)}]")
    return x


def _bound(b, missing: str = "inf") -> str:
    return missing if b is None else f"{b:g}"


def _clip_repr(value, n: int = 40) -> str:
    if isinstance(value, int) and not isinstance(value, bool) and value.bit_length() > 128:
        return f"<integer of {value.bit_length()} bits>"
    r = repr(value)
    return r if len(r) <= n else r[:n] + "..."


# ----------------------------------------------------------------------------------------- memory

def array_budget() -> int:
    """Bytes one input-sized array may take: ``SCANMAP_MAX_ARRAY_BYTES`` or :data:`DEFAULT_ARRAY_BUDGET`."""
    env = os.environ.get("SCANMAP_MAX_ARRAY_BYTES")
    if env:
        try:
            return max(1, int(float(env)))
        except (ValueError, OverflowError):
            raise ScanmapError(f"SCANMAP_MAX_ARRAY_BYTES = {env!r} is not a number of bytes") from None
    return DEFAULT_ARRAY_BUDGET


def check_alloc(shape, itemsize: int, what: str, budget: int | None = None,
                error: type[ScanmapError] = ScanmapError) -> None:
    """Raise ``error`` before allocating an array of ``shape`` (int or tuple; floats allowed, so that
    sizes computed from input need no int conversion first) and ``itemsize`` bytes per element when it
    would exceed ``budget`` bytes (default :func:`array_budget`)."""
    dims = shape if isinstance(shape, (tuple, list)) else (shape,)
    budget = array_budget() if budget is None else budget
    total = float(itemsize)
    for d in dims:
        d = float(d)
        if not math.isfinite(d) or d < 0:
            raise error(f"{what}: array size {tuple(dims)} is not a valid size")
        total *= d
    if total > budget:
        raise error(f"{what} needs {_human(total)} (shape {' x '.join(f'{float(d):.0f}' for d in dims)}), "
                    f"over the memory budget of {_human(budget)}")


def _human(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if n < 1024 or unit == "TiB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{n:.0f} B"
        n /= 1024
    return f"{n:.1f} TiB"  # pragma: no cover


# ----------------------------------------------------------------------------------------- images

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_CHANNELS = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}


def png_header(path: str | Path, error: type[ScanmapError] = ScanmapError) -> tuple[int, int, int, int]:
    """``(width, height, bit depth, channels)`` from a PNG's IHDR chunk, read without decoding."""
    head = read_bytes(path, str(path), error, max_bytes=33, head=True)
    if len(head) < 33 or head[:8] != _PNG_SIGNATURE or head[12:16] != b"IHDR":
        raise error(f"{path} is not a PNG file")
    width, height, depth, color = struct.unpack(">IIBB", head[16:26])
    if color not in _PNG_CHANNELS or depth not in (1, 2, 4, 8, 16):
        raise error(f"{path}: PNG colour type {color} / bit depth {depth} is invalid")
    return width, height, depth, _PNG_CHANNELS[color]


def check_png(path: str | Path, budget: int | None = None, error: type[ScanmapError] = ScanmapError) -> tuple[int, int]:
    """``(width, height)`` of a PNG whose decoded size fits ``budget`` bytes; else ``error``."""
    width, height, depth, channels = png_header(path, error)
    if width == 0 or height == 0:
        raise error(f"{path}: PNG of {width}x{height} pixels is empty")
    check_alloc((height, width, channels), max(1, depth // 8), f"decoding {path} ({width}x{height} px)", budget, error)
    return width, height
