"""ifm PCIC result chunks: parse and build (header versions 1-3).

A PCIC result content is ``b"star" + chunk* + b"stop"``. Each chunk starts with a little-endian
uint32 header (offsets in bytes):

    0 type, 4 chunk size (incl. header and padding), 8 header size, 12 header version,
    16 width, 20 height, 24 pixel format, 28 timestamp (us), 32 frame count,
    v2+: 36 status, 40 timestamp sec, 44 timestamp nsec,
    v3:  48 .. header size: JSON metadata (NUL padded).

Every length is checked against the bytes actually present before anything is sliced, so a lying
length field raises :class:`ChunkError` instead of allocating or reading past the buffer. Pixel data
is returned as read-only numpy views on the input (no copies).
"""
from __future__ import annotations

import json
import struct
from dataclasses import dataclass, field

import numpy as np

from scanmap.errors import DeviceError
from scanmap.safeio import loads_json


class ChunkError(DeviceError):
    """A malformed PCIC result or chunk."""


# chunk type -> name (ifm O3D3xx / O3R image chunk ids)
CHUNK_TYPES: dict[int, str] = {
    100: "radial_distance",
    101: "amplitude",            # normalised amplitude
    103: "raw_amplitude",
    104: "grayscale",
    105: "distance_noise",
    200: "x",
    201: "y",
    202: "z",
    223: "unit_vectors",
    300: "confidence",
    302: "diagnostic",
    305: "json_diagnostic",
    400: "extrinsic_calibration",
    401: "intrinsic_calibration",
    402: "inverse_intrinsic_calibration",
    420: "tof_info",
    500: "json_model",
}
# chunks whose width x height x pixel format must describe the payload
IMAGE_TYPES = frozenset({100, 101, 103, 104, 105, 200, 201, 202, 223, 300})
CHUNK_IDS: dict[str, int] = {v: k for k, v in CHUNK_TYPES.items()}

# pixel format -> (numpy dtype, channels)
PIXEL_FORMATS: dict[int, tuple[str, int]] = {
    0: ("u1", 1), 1: ("i1", 1), 2: ("<u2", 1), 3: ("<i2", 1), 4: ("<u4", 1), 5: ("<i4", 1),
    6: ("<f4", 1), 7: ("<u8", 1), 8: ("<f8", 1), 10: ("<f4", 3),
}
_FORMAT_OF_DTYPE = {(np.dtype(d).str.lstrip("<>|"), c): k for k, (d, c) in PIXEL_FORMATS.items()}

HEADER_V1 = 36
HEADER_V2 = 48
MAX_SIDE = 1 << 14          # no ifm imager is wider than this; bigger values are corrupt
_U32x9 = struct.Struct("<9I")
_U32x3 = struct.Struct("<3I")


@dataclass(frozen=True)
class Chunk:
    type: int
    width: int
    height: int
    pixel_format: int
    header_version: int
    timestamp_us: int
    frame_count: int
    status: int | None = None
    timestamp_ns: int | None = None        # v2+: sec * 1e9 + nsec
    meta: dict = field(default_factory=dict)   # v3 JSON metadata
    data: memoryview = memoryview(b"")     # pixel bytes without padding

    @property
    def name(self) -> str:
        return CHUNK_TYPES.get(self.type, f"chunk_{self.type}")

    def image(self) -> np.ndarray:
        """Pixels as a read-only view: (height, width) or (height, width, 3) for 3-channel formats."""
        dtype, ch = PIXEL_FORMATS[self.pixel_format]
        arr = np.frombuffer(self.data, dtype=dtype)
        shape = (self.height, self.width) if ch == 1 else (self.height, self.width, ch)
        return arr.reshape(shape)

    def values(self, dtype: str = "<f4") -> np.ndarray:
        """The payload as a flat array of ``dtype`` (calibration chunks are flat float32 lists)."""
        n = len(self.data) // np.dtype(dtype).itemsize
        return np.frombuffer(self.data, dtype=dtype, count=n)


def parse_chunk(buf, offset: int = 0) -> tuple[Chunk, int]:
    """Parse one chunk at ``offset`` of ``buf``; returns (chunk, offset of the next chunk)."""
    mv = memoryview(buf)
    avail = len(mv) - offset
    if avail < HEADER_V1:
        raise ChunkError(f"truncated chunk header at byte {offset}: {avail} bytes left, need {HEADER_V1}")
    (ctype, size, hsize, hver, width, height, pfmt, ts_us, fcount) = _U32x9.unpack_from(mv, offset)
    if hver < 1 or hver > 255:
        raise ChunkError(f"chunk {ctype} at byte {offset}: bad header version {hver}")
    if hsize < HEADER_V1 or hsize > size:
        raise ChunkError(f"chunk {ctype} at byte {offset}: header size {hsize} outside [{HEADER_V1}, chunk size {size}]")
    if size > avail:
        raise ChunkError(f"chunk {ctype} at byte {offset}: chunk size {size} exceeds the {avail} bytes left")
    status = ts_ns = None
    meta: dict = {}
    if hver >= 2:
        if hsize < HEADER_V2:
            raise ChunkError(f"chunk {ctype} at byte {offset}: v{hver} header size {hsize} < {HEADER_V2}")
        status, sec, nsec = _U32x3.unpack_from(mv, offset + 36)
        ts_ns = sec * 1_000_000_000 + nsec
    if hver >= 3 and hsize > HEADER_V2:
        raw = bytes(mv[offset + HEADER_V2: offset + hsize]).split(b"\0", 1)[0].strip()
        if raw:
            meta = loads_json(raw, f"chunk {ctype} at byte {offset}: v3 metadata", expect=dict, error=ChunkError)
    body = size - hsize
    if width > MAX_SIDE or height > MAX_SIDE:
        raise ChunkError(f"chunk {ctype} at byte {offset}: implausible size {width}x{height}")
    nbytes = -1
    if pfmt in PIXEL_FORMATS and width * height > 0:
        dtype, ch = PIXEL_FORMATS[pfmt]
        nbytes = width * height * ch * np.dtype(dtype).itemsize
        if nbytes > body:
            if ctype in IMAGE_TYPES:
                raise ChunkError(f"chunk {ctype} at byte {offset}: {width}x{height} format {pfmt} needs "
                                 f"{nbytes} bytes, chunk holds {body}")
            nbytes = -1     # info chunks (e.g. 420) carry the image size but a struct payload
    if nbytes < 0:
        # calibration / info chunks: opaque payload, exposed as a flat byte row
        nbytes, pfmt, width, height = body, 0, body, 1
    data = mv[offset + hsize: offset + hsize + nbytes].toreadonly()
    chunk = Chunk(ctype, width, height, pfmt, hver, ts_us, fcount, status, ts_ns, meta, data)
    # size 0 would loop forever; HEADER_V1 minimum already guarantees progress
    return chunk, offset + size


def parse_result(content) -> dict[int, Chunk]:
    """Parse a result content ``b"star" ... b"stop"`` (no ticket, optional trailing CRLF).

    Returns {chunk type: Chunk}; if a type repeats, the first wins. Raises ChunkError.
    """
    mv = memoryview(content)
    n = len(mv)
    if n >= 2 and mv[n - 2:n] == b"\r\n":
        n -= 2
    if n < 8 or mv[:4] != b"star" or mv[n - 4:n] != b"stop":
        head = bytes(mv[:8])
        raise ChunkError(f"PCIC result does not start with 'star' and end with 'stop' (starts {head!r}, {n} bytes)")
    body = mv[4:n - 4]
    out: dict[int, Chunk] = {}
    off = 0
    while off < len(body):
        chunk, off = parse_chunk(body, off)
        out.setdefault(chunk.type, chunk)
    return out


def pixel_format_of(image: np.ndarray) -> int:
    ch = 1 if image.ndim == 2 else image.shape[2]
    key = (image.dtype.str.lstrip("<>|"), ch)
    if key not in _FORMAT_OF_DTYPE:
        raise ChunkError(f"no PCIC pixel format for dtype {image.dtype} with {ch} channels")
    return _FORMAT_OF_DTYPE[key]


def encode_chunk(ctype: int, image: np.ndarray, *, header_version: int = 2, frame_count: int = 0,
                 timestamp_ns: int = 0, status: int = 0, meta: dict | None = None,
                 pixel_format: int | None = None) -> bytes:
    """Build one chunk; ``image`` (H,W), (H,W,3) or a flat 1-D array (calibration values)."""
    img = np.ascontiguousarray(image)
    if img.ndim == 1:
        width, height = img.size, 1
        pfmt = pixel_format if pixel_format is not None else pixel_format_of(img.reshape(1, -1))
    else:
        height, width = img.shape[:2]
        pfmt = pixel_format if pixel_format is not None else pixel_format_of(img)
    dtype = PIXEL_FORMATS[pfmt][0]
    data = img.astype(dtype, copy=False).tobytes()
    if header_version >= 3:
        js = json.dumps(meta or {}, separators=(",", ":")).encode()
        hsize = HEADER_V2 + ((len(js) + 1 + 3) // 4) * 4
        extra = js + b"\0" * (hsize - HEADER_V2 - len(js))
    elif header_version == 2:
        hsize, extra = HEADER_V2, b""
    else:
        hsize, extra = HEADER_V1, b""
    pad = (-len(data)) % 4
    size = hsize + len(data) + pad
    ts_us = (timestamp_ns // 1000) & 0xFFFFFFFF
    head = _U32x9.pack(ctype, size, hsize, header_version, width, height, pfmt, ts_us, frame_count & 0xFFFFFFFF)
    if header_version >= 2:
        head += _U32x3.pack(status, (timestamp_ns // 1_000_000_000) & 0xFFFFFFFF, timestamp_ns % 1_000_000_000)
    return head + extra + data + b"\0" * pad


def encode_result(chunks: list[bytes]) -> bytes:
    """``b"star" + chunks + b"stop"`` (the PCIC result content without ticket and CRLF)."""
    return b"star" + b"".join(chunks) + b"stop"
