"""Issue 19 reproducers: inputs that asked for gigabytes. Each runs under bounded_memory (500 MB peak)."""
from __future__ import annotations

import gzip
import struct
import zlib

import numpy as np
import pytest

from bad_input import bounded_memory, write_session
from scanmap.errors import ScanmapError, SessionError
from scanmap.safeio import check_alloc, check_png


def _gzip_bomb(path, n_bytes, unit=b"\n"):
    """A gzip member of n_bytes of `unit`, written piece by piece (never held whole)."""
    piece = unit * (1 << 20)
    c = zlib.compressobj(9, zlib.DEFLATED, 31)
    with open(path, "wb") as f:
        for _ in range(n_bytes // len(piece)):
            f.write(c.compress(piece))
        f.write(c.flush())
    return path


@pytest.mark.parametrize("unit", [b"\n", b"x", b" \r\n"])
def test_rec_gzip_bomb_is_read_incrementally(tmp_path, unit):
    from devices.lighthouse.rec import read_rec

    p = _gzip_bomb(tmp_path / "bomb.rec.gz", 64 << 20, unit)
    assert p.stat().st_size < 1 << 20
    with bounded_memory(100e6):         # held whole, 64 MB of text took > 128 MB (bytes + str + lines)
        try:
            rec = read_rec(p)
            assert not rec.devices
        except ScanmapError:
            pass


def test_pcap_gzip_bomb_is_refused(tmp_path, monkeypatch):
    from devices.lighthouse.pcap import replay_pcap

    monkeypatch.setenv("SCANMAP_MAX_ARRAY_BYTES", str(16 << 20))
    p = _gzip_bomb(tmp_path / "bomb.pcap.gz", 64 << 20, b"\0")
    # (the capture is now read incrementally: refused at its header, never inflated whole)
    with bounded_memory(60e6), pytest.raises(ScanmapError, match="decompresses to more than|not a little-endian pcap"):
        replay_pcap(p)


def _png_header(width, height, depth=16, color=0):
    ihdr = struct.pack(">IIBBBBB", width, height, depth, color, 0, 0, 0)
    chunk = struct.pack(">I", 13) + b"IHDR" + ihdr + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))
    return b"\x89PNG\r\n\x1a\n" + chunk


def test_png_header_checked_before_decoding(tmp_path):
    s = write_session(tmp_path / "s")
    big = _png_header(30000, 30000) + b"\0" * 1000
    (s / "depth" / "000001.png").write_bytes(big)
    with pytest.raises(SessionError, match="budget"):
        check_png(s / "depth" / "000001.png", 256 << 20, SessionError)
    from scanmap.session import open_session
    sess = open_session(s)
    with bounded_memory(100e6):
        frames = list(sess.iter_frames())          # the bomb is warned about and skipped
    assert [f.index for f in frames] == [0, 2]
    (s / "depth" / "000001.png").write_bytes(b"\x89PNG\r\n\x1a\n")
    assert [f.index for f in sess.iter_frames()] == [0, 2]


def test_check_alloc():
    check_alloc((100, 100), 8, "x", budget=80_000)
    with pytest.raises(ScanmapError, match="budget"):
        check_alloc((100, 101), 8, "x", budget=80_000)
    with pytest.raises(ScanmapError, match="not a valid size"):
        check_alloc((float("inf"), 2), 1, "x")


def test_obstacles_fine_grid_is_bounded():
    """[obstacles] grid = 0.002 asked for 21.5 GiB (a dense grid over the map's bounding box). The
    labelling is sparse now; the per-piece grids left are checked against the budget (check_alloc)."""
    import open3d  # noqa: F401  (imported lazily by the floor fit: not under tracemalloc, which slows imports)

    from pipelines.obstacles import MapInput, find_obstacles
    from scanmap.config import ObstaclesConfig

    rng = np.random.default_rng(0)
    floor = np.column_stack([rng.uniform(0, 10, 3000), rng.uniform(0, 10, 3000), rng.normal(0, 1e-3, 3000)])
    clutter = rng.uniform([1, 1, 0.05], [9, 9, 2.5], (500, 3))      # spread over 8 x 8 x 2.4 m
    # one dense piece 1 m across (every 1 cm): at 2 mm its height-cut grid is 500^3 cells
    g = np.arange(0, 1.0, 0.01)
    face = np.array(np.meshgrid(g, g, [0.05, 1.05])).reshape(3, -1).T + [4, 4, 0]
    pts = np.concatenate([floor, clutter, face])
    with bounded_memory(500e6):
        try:
            find_obstacles(MapInput(pts, 0.01), ObstaclesConfig(grid=0.002, walls=False))
        except ScanmapError as exc:
            assert "memory budget" in str(exc) or "obstacle" in str(exc)
