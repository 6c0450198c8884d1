"""A recording streamed out segment by segment (offline.solve_file's `sink`, poseout.DeviceWriter): the same cycles
and light poses as held whole, the fused ones close, the files as `lighthouse solve` writes them.

Real recording from ../shared/data/lighthouse (libsurvive's haagh-tracking, 15 s, three devices), read in parts of
1 MiB and cut into segments of 4 s with 1 s margins, so that a short file has the seams of a long one.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from devices.lighthouse.merit import figure_of_merit
from devices.lighthouse.offline import solve_file
from devices.lighthouse.poseout import DeviceWriter, in_core

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "lighthouse"
if not DATA.exists():
    DATA = Path("/work/shared/data/lighthouse")
SEGMENT = (4.0, 1.0)


@pytest.fixture(scope="module")
def haagh():
    f = DATA / "haagh-tracking.rec.gz"
    if not f.exists():
        pytest.skip(f"{f} not available")
    return f


def _streamed(f, smooth: bool):
    got = {}

    def sink(ds, core):
        k = in_core(ds.sol.t, core)
        got.setdefault(ds.name, []).append((ds.sol.t[k], ds.sol.T_world_obj[k], ds.sol.valid[k], core))
    res = solve_file(f, part_bytes=1 << 20, smooth=smooth, sink=sink, segment=SEGMENT)
    return res, got


def test_light_poses_streamed_are_those_held_whole(haagh):
    whole = solve_file(haagh, part_bytes=1 << 20, smooth=False)
    res, got = _streamed(haagh, smooth=False)
    assert not res.devices and sorted(got) == sorted(d.name for d in whole.devices)
    for d in whole.devices:
        parts = got[d.name]
        assert len(parts) >= 3                                   # 15 s in 4 s cores
        cores = [p[3] for p in parts]
        assert cores[0][0] == -np.inf and cores[-1][1] == np.inf
        assert all(a[1] == b[0] for a, b in zip(cores[:-1], cores[1:]))     # the cores tile the time
        t = np.concatenate([p[0] for p in parts])
        assert np.array_equal(t, d.sol.t)                        # every cycle once, in order
        assert np.array_equal(np.concatenate([p[1] for p in parts]), d.sol.T_world_obj)
        assert np.array_equal(np.concatenate([p[2] for p in parts]), d.sol.valid)


def test_fused_poses_streamed_stay_near_those_held_whole(haagh):
    """Each segment is fused with its own gyro bias (and accelerometer bias and gravity) over its core and margins:
    the poses move a little from one fusion of the whole file, most near the seams."""
    whole = solve_file(haagh, part_bytes=1 << 20)
    _, got = _streamed(haagh, smooth=True)
    for d in whole.devices:
        T = np.concatenate([p[1] for p in got[d.name]])
        v = d.sol.valid
        dp = np.linalg.norm(T[v, :3, 3] - d.sol.T_world_obj[v, :3, 3], axis=1)
        assert np.median(dp) < 1.5e-3 and np.percentile(dp, 95) < 5e-3, (d.name, np.median(dp))


def test_writer_files_and_merit_match_the_whole_solution(haagh, tmp_path):
    whole = solve_file(haagh, part_bytes=1 << 20, smooth=False)
    writers = {}

    def sink(ds, core):
        if ds.name not in writers:
            writers[ds.name] = DeviceWriter(ds.name, ds.serial, tmp_path / "poses.csv")
        writers[ds.name].add(ds, core)
    res = solve_file(haagh, part_bytes=1 << 20, smooth=False, sink=sink, segment=SEGMENT)
    for d in whole.devices:
        path = tmp_path / f"poses_{d.name}.csv"
        fm = writers[d.name].finish(path, res.stations)
        ref = figure_of_merit(d.name, d.sol, whole.stations, d.t_span, d.stations_seen)
        assert (fm.poses, fm.valid, fm.no_pose, fm.stations_used) == (ref.poses, ref.valid, ref.no_pose, ref.stations_used)
        assert fm.valid_share == pytest.approx(ref.valid_share, abs=1e-12)
        assert fm.median_rms_mrad == pytest.approx(ref.median_rms_mrad, rel=1e-6)   # (kept as float32)
        assert len(fm.jumps) == len(ref.jumps)
        rows = [r.split(",") for r in path.read_text().splitlines()[1:]]
        assert np.allclose([float(r[0]) for r in rows], d.sol.t, atol=1e-6)
        assert np.array_equal([r[-1] == "1" for r in rows], d.sol.valid)
        q = path.with_suffix(".quality.csv").read_text().splitlines()
        assert len(q) == len(d.sol.t) + 1 and path.with_suffix(".merit.json").exists()
    assert not list(tmp_path.glob(".*part"))                     # the hidden files moved into place


def test_a_capture_streamed_in_parts_has_the_poses_of_one_read_whole(monkeypatch):
    """tracker-lh-move (22.9 s, RF tracker, a base station moved and relocalised): decoded in parts of 2 s, each
    part's sweeps and IMU samples taken out of the stream; the light poses are those of the whole capture (the
    solver, its relocalisation and the sync anchors carried over), the fused ones within a few hundredths of a mm
    but at the seams of the segments."""
    import devices.lighthouse.offline as offline
    f = DATA / "tracker-lh-move.pcap.gz"
    if not f.exists():
        pytest.skip(f"{f} not available")
    monkeypatch.setattr(offline, "PART_S", 2.0)
    for smooth in (False, True):
        whole = solve_file(f"pcap://{f}", smooth=smooth)
        got = []

        def sink(ds, core):
            k = in_core(ds.sol.t, core)
            got.append((ds.sol.t[k], ds.sol.T_world_obj[k], ds.sol.valid[k], ds.sol.station_events))
        res = solve_file(f"pcap://{f}", smooth=smooth, sink=sink, segment=SEGMENT)
        (d,) = whole.devices
        assert len(got) >= 4 and res.warnings == whole.warnings
        assert np.array_equal(np.concatenate([g[0] for g in got]), d.sol.t)
        assert np.array_equal(np.concatenate([g[2] for g in got]), d.sol.valid)
        assert got[-1][3] == d.sol.station_events and any(e[2] == "relocalised" for e in got[-1][3])
        T, v = np.concatenate([g[1] for g in got]), d.sol.valid
        dp = np.linalg.norm(T[v, :3, 3] - d.sol.T_world_obj[v, :3, 3], axis=1)
        if smooth:
            assert np.median(dp) < 1e-4 and np.percentile(dp, 95) < 1e-3
        else:
            assert dp.max() == 0.0


def _info(capsys, source: str) -> dict:
    import json

    from scanmap.cli import main
    assert main(["lighthouse", "info", source, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


@pytest.mark.parametrize("name", ["lh2_test_cal.pcap.gz", "tracker-lh-move.pcap.gz", "tracker-gen2-buttons.pcap.gz",
                                  "tracker-gen2-wired-buttons.pcap.gz", "tracker-gen1-wired-buttons.pcap.gz"])
def test_info_of_a_capture_taken_in_parts_is_that_of_one_read_whole(monkeypatch, capsys, name):
    """`lighthouse info` takes each device's rows out of its stream every PART_S s of capture time: decoded in
    parts of 0.5 s, every figure of the summary (counts, IMU rate, channels, calibration, RF modes) is the one
    of the capture held whole (RF raw mode 0 startup, bare LH1 pulses, LH2 sweeps)."""
    import devices.lighthouse.offline as offline
    f = DATA / name
    if not f.exists():
        pytest.skip(f"{f} not available")
    monkeypatch.setattr(offline, "PART_S", 1e9)
    whole = _info(capsys, f"pcap://{f}")
    monkeypatch.setattr(offline, "PART_S", 0.5)
    assert _info(capsys, f"pcap://{f}") == whole
    assert any(s["imu_samples"] > 1000 for s in whole["streams"])


def _repeated_capture(src: Path, out: Path, copies: int) -> None:
    """`src` repeated `copies` times, each copy's packet times moved on by its span (bench_lighthouse_long)."""
    import importlib.util
    spec = importlib.util.spec_from_file_location("bench_long", Path(__file__).resolve().parents[1] / "bench"
                                                  / "bench_lighthouse_long.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    one = bench.build_long_pcap(src, out, 0.0001)
    bench.build_long_pcap(src, out, copies * one / 60)
    (out.parent / (out.name + ".usbdevs")).write_bytes((src.parent / (src.name + ".usbdevs")).read_bytes())


def test_info_of_a_long_capture_holds_a_part_at_a_time(monkeypatch, capsys, tmp_path):
    """tracker-gen1-wired-buttons (bare LH1 pulses) repeated 2 and 12 times, in parts of 5 s: the peak allocation
    of `lighthouse info` does not grow with the capture (held whole: 3.1 -> 11.2 MB)."""
    import tracemalloc

    import devices.lighthouse.offline as offline
    src = DATA / "tracker-gen1-wired-buttons.pcap.gz"
    if not src.exists():
        pytest.skip(f"{src} not available")
    monkeypatch.setattr(offline, "PART_S", 5.0)
    peak = {}
    for copies in (2, 12):
        f = tmp_path / f"x{copies}.pcap.gz"
        _repeated_capture(src, f, copies)
        tracemalloc.start()
        try:
            info = _info(capsys, f"pcap://{f}")
            peak[copies] = tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()
        assert info["streams"][0]["lh1_pulses"] > 4000 * copies
    assert peak[12] < 1.3 * peak[2], peak


def test_bare_pulses_packed_part_by_part_solve_as_held_whole(monkeypatch):
    """tracker-gen1-wired-buttons (a wired 2017 tracker, bare light pulses): decoded in parts of 1 s, its pulses
    and IMU samples are taken out of the stream as arrays every part (`offline._Packed`) and solved at the end:
    the poses, the fused ones too, are bit for bit those of the capture held whole."""
    import devices.lighthouse.offline as offline
    f = DATA / "tracker-gen1-wired-buttons.pcap.gz"
    if not f.exists():
        pytest.skip(f"{f} not available")
    whole = solve_file(f"pcap://{f}")
    monkeypatch.setattr(offline, "PART_S", 1.0)
    taken = []
    real = offline._Packed.take
    monkeypatch.setattr(offline._Packed, "take", lambda self, d: (taken.append(len(d.light_lh1)), real(self, d)))
    got = []
    res = solve_file(f"pcap://{f}", sink=lambda ds, core: got.append(ds), segment=SEGMENT)
    (d,) = whole.devices
    assert len(taken) >= 4 and sum(taken) > 4000 and res.warnings == whole.warnings
    (g,) = got
    assert np.array_equal(g.sol.t, d.sol.t) and np.array_equal(g.sol.valid, d.sol.valid) and d.sol.valid.mean() > 0.9
    assert np.array_equal(g.sol.T_world_obj, d.sol.T_world_obj)
