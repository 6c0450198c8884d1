"""map.ply: the fused map as a binary little-endian PLY with float32 coordinates and the fusion's
per-voxel fields, readable by Open3D, trimesh, CloudCompare and PCL.

Vertex properties: x y z (float32, metres), nx ny nz (float32, unit), weight (float32, summed
fusion weight), observations (uint32, points fused into the voxel), frames_seen (uint32, frames that
saw it), then where the map has them: amplitude (float32, mean ToF amplitude) and tentative (uint8,
1 = voxel made only of points that passed the relaxed filter). Header comments carry
`key value` pairs: scanmap version, frame, units, voxel_size.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from scanmap.errors import ScanmapError

_PLY_TYPES = {"f4": "float", "u4": "uint", "u1": "uchar", "f8": "double", "i4": "int", "u2": "ushort"}
_NUMPY_TYPES = {v: k for k, v in _PLY_TYPES.items()} | {"float32": "f4", "uint32": "u4", "uint8": "u1",
                                                        "float64": "f8", "int32": "i4", "uint16": "u2"}


def map_vertices(fused) -> np.ndarray:
    """FusedMap (pipelines.fusion) -> (n,) structured array of the PLY vertex properties."""
    cols = [("x", "f4"), ("y", "f4"), ("z", "f4"), ("nx", "f4"), ("ny", "f4"), ("nz", "f4"),
            ("weight", "f4"), ("observations", "u4"), ("frames_seen", "u4")]
    amplitude = getattr(fused, "amplitude", None)
    tentative = getattr(fused, "tentative", None)
    if amplitude is not None:
        cols.append(("amplitude", "f4"))
    if tentative is not None:
        cols.append(("tentative", "u1"))
    v = np.empty(len(fused), dtype=[(name, "<" + t) for name, t in cols])
    for i, axis in enumerate("xyz"):
        v[axis] = fused.points[:, i]
        v["n" + axis] = fused.normals[:, i]
    v["weight"] = fused.weights
    v["observations"] = fused.counts
    v["frames_seen"] = fused.frames
    if amplitude is not None:
        v["amplitude"] = amplitude
    if tentative is not None:
        v["tentative"] = tentative
    return v


def export_ply(vertices: np.ndarray, comments: dict[str, object]) -> bytes:
    """(n,) structured array + header `comment key value` lines -> binary PLY bytes."""
    header = ["ply", "format binary_little_endian 1.0"]
    header += [f"comment {k} {v}" for k, v in comments.items()]
    header.append(f"element vertex {len(vertices)}")
    for name in vertices.dtype.names:
        header.append(f"property {_PLY_TYPES[vertices.dtype[name].str[1:]]} {name}")
    header.append("end_header")
    return ("\n".join(header) + "\n").encode("ascii") + vertices.astype(vertices.dtype.newbyteorder("<")).tobytes()


def write_map_ply(path, fused, frame: str = "map") -> Path:
    """Write the fused map to `path` (atomic rename): float32 fields, header with frame, units, voxel."""
    from scanmap import __version__

    comments = {"scanmap": __version__, "content": "fused_map", "frame": frame, "units": "m",
                "voxel_size": f"{fused.voxel:g}"}
    data = export_ply(map_vertices(fused), comments)
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)
    return path


def load_ply(path) -> tuple[np.ndarray, dict[str, str]]:
    """Read a binary little-endian PLY of vertices -> ((n,) structured array, {comment key: value})."""
    raw = Path(path).read_bytes()
    end = raw.find(b"end_header\n")
    if not raw.startswith(b"ply\n") or end < 0:
        raise ScanmapError(f"{path}: not a PLY file")
    header = raw[:end].decode("ascii", "replace").splitlines()
    if "format binary_little_endian 1.0" not in header:
        raise ScanmapError(f"{path}: only binary little-endian PLY is read here")
    comments, cols, n, element = {}, [], 0, None
    for line in header:
        parts = line.split()
        if parts[:1] == ["comment"] and len(parts) >= 2:
            comments[parts[1]] = " ".join(parts[2:])
        elif parts[:1] == ["element"]:
            element = parts[1]
            if element == "vertex":
                n = int(parts[2])
        elif parts[:1] == ["property"] and element == "vertex":
            if parts[1] == "list" or parts[1] not in _NUMPY_TYPES:
                raise ScanmapError(f"{path}: unsupported vertex property {line!r}")
            cols.append((parts[2], "<" + _NUMPY_TYPES[parts[1]]))
    dtype = np.dtype(cols)
    body = raw[end + len(b"end_header\n"):]
    if len(body) < n * dtype.itemsize:
        raise ScanmapError(f"{path}: truncated: {len(body)} bytes for {n} vertices of {dtype.itemsize}")
    return np.frombuffer(body, dtype=dtype, count=n), comments
