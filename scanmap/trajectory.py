"""TUM trajectory files (``t tx ty tz qx qy qz qw``, one pose per line): the camera-pose format that
reconstructions write and the evaluator and importers read."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from scanmap import geometry
from scanmap.errors import ScanmapError
from scanmap.safeio import MAX_COORD_M, read_text


def format_tum(t: np.ndarray, T: np.ndarray, header: str = "") -> str:
    """TUM text for times ``t (n,)`` and poses ``T (n, 4, 4)``, with an optional ``# header`` line."""
    pos, q = geometry.pose7_from_T(np.asarray(T).reshape(-1, 4, 4))
    lines = [f"# {header}"] if header else []
    lines += [f"{ti:.6f} {p[0]:.6f} {p[1]:.6f} {p[2]:.6f} {qi[0]:.8f} {qi[1]:.8f} {qi[2]:.8f} {qi[3]:.8f}"
              for ti, p, qi in zip(np.atleast_1d(t), pos, q)]
    return "\n".join(lines) + "\n"


def write_tum(path: str | Path, t: np.ndarray, T: np.ndarray, header: str = "") -> None:
    Path(path).write_text(format_tum(t, T, header))


def parse_tum(text: str, name: str = "trajectory") -> tuple[np.ndarray, np.ndarray]:
    """Times ``(n,)`` and poses ``(n, 4, 4)`` of TUM text. Comment (#) and blank lines are skipped; a
    line with the wrong number of fields, non-finite values or a non-unit quaternion is an error
    naming the line."""
    rows = []
    for no, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.replace(",", " ").split()
        try:
            vals = [float(v) for v in parts]
        except ValueError:
            raise ScanmapError(f"{name}:{no}: not a TUM pose line: {s[:60]!r}") from None
        if len(vals) != 8 or not np.all(np.isfinite(vals)):
            raise ScanmapError(f"{name}:{no}: expected 8 finite numbers (t tx ty tz qx qy qz qw), got {s[:60]!r}")
        if max(abs(v) for v in vals[1:4]) > MAX_COORD_M:
            raise ScanmapError(f"{name}:{no}: position {vals[1:4]} is beyond {MAX_COORD_M:g} m (a corrupt value)")
        q = np.array(vals[4:8])
        scale = np.abs(q).max()        # the plain norm of 1e200 overflows
        if scale == 0 or abs(scale * np.linalg.norm(q / scale) - 1) > 0.01:
            raise ScanmapError(f"{name}:{no}: quaternion {q.tolist()} is not unit length")
        rows.append(vals)
    if not rows:
        return np.zeros(0), np.zeros((0, 4, 4))
    a = np.array(rows)
    return a[:, 0], geometry.T_from_pose7(a[:, 1:4], a[:, 4:8] / np.linalg.norm(a[:, 4:8], axis=1, keepdims=True))


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory file; see :func:`parse_tum`."""
    path = Path(path)
    return parse_tum(read_text(path, max_bytes=1 << 30), str(path))
