"""A recording read and solved in parts (memory bounded on long recordings): the same tables, clocks and poses.

`offline.solve_file` reads a `.rec` in parts of `part_bytes` of text (`rec.iter_rec_parts`), maps each part's
device ticks with clocks carried across the parts (`imu.HostClock`) and solves every device's cycles with one
`CycleSolver` from part to part, the last cycle begun carried into the next part. A recording of one part must
be solved exactly as a whole; in parts, the cycles must be the same ones and the poses within a few hundredths
of a millimetre (the clock offset of the first part is that part's lower envelope of the USB delay).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from devices.lighthouse.imu import HostClock, device_to_host_time
from devices.lighthouse.rec import iter_rec_parts, read_rec

DATA = Path(__file__).resolve().parents[1].parent / "shared/data/lighthouse"
if not DATA.is_dir():
    DATA = Path("/work/shared/data/lighthouse")
LH2 = DATA / "lh2_test_cal.rec.gz"
need_data = pytest.mark.skipif(not LH2.exists(), reason="shared Lighthouse recordings not beside the clone")


def _ticks(n: int, rng, step_s: float = 1e-3):
    """(timecode (n,) 32-bit wrapping, host s (n,)): a device clock read through a USB delay of 0.2-2 ms."""
    t_dev = 100.0 + np.arange(n) * step_s
    tc = np.round(t_dev * 48e6).astype(np.int64) % (1 << 32)
    return tc, t_dev + rng.uniform(2e-4, 2e-3, n)


def test_a_clock_mapped_in_parts_is_the_whole_mapping_once_its_lowest_delay_is_seen():
    rng = np.random.default_rng(5)
    tc, th = _ticks(6000, rng)
    th[3000:] += 5.0                            # a clock step: a new stretch, mid part
    th[[10, 3000]] -= 3e-3                      # each stretch's lowest delay, in its first part
    whole = device_to_host_time(tc, th)
    for cuts in ([2000, 4000], [3000], [11, 12, 5999], [3000, 3001]):
        c = HostClock()
        parts = np.split(np.arange(len(tc)), cuts)
        got = np.concatenate([c.map(tc[p], th[p]) for p in parts])
        assert np.abs(got - whole).max() < 1e-9, cuts
    # a lower delay in a later part lowers the offset from there on: the parts before keep theirs
    th2 = th.copy()
    th2[5000] -= 4e-3
    c = HostClock()
    a, b = c.map(tc[:4500], th2[:4500]), c.map(tc[4500:], th2[4500:])
    whole2 = device_to_host_time(tc, th2)
    assert np.abs(b - whole2[4500:]).max() < 1e-9
    lag = a[3000:] - whole2[3000:4500]
    assert np.ptp(lag) < 1e-9 and lag[0] == pytest.approx(th2[3000] - th2[5000] + 2.0, abs=1e-6) and lag[0] > 0
    assert np.abs(a[:3000] - whole2[:3000]).max() < 1e-9


@need_data
def test_the_parts_of_a_recording_hold_its_tables_row_for_row():
    whole = read_rec(LH2)
    problems = []
    parts = list(iter_rec_parts(LH2, 1 << 20, problems))
    assert len(parts) >= 3 and problems and all(p in whole.warnings for p in problems)   # (a cut stream)
    assert sum(p.lines for p in parts) == whole.lines
    assert all(p.lh_poses.keys() == whole.lh_poses.keys() for p in parts)
    for name, d in whole.devices.items():
        assert all(p.devices[name].config == d.config for p in parts if name in p.devices)
        for op, cols in d.events.items():
            for c, v in cols.items():
                got = np.concatenate([p.devices[name].events[op][c] for p in parts
                                      if name in p.devices and op in p.devices[name].events])
                assert np.array_equal(got, v), (name, op, c)
    one = list(iter_rec_parts(LH2, 1 << 40, []))
    assert len(one) == 1 and one[0].span == whole.span and one[0].lines == whole.lines


@need_data
def test_a_recording_solved_in_parts_gives_the_poses_of_the_whole():
    from devices.lighthouse.offline import solve_file
    whole = solve_file(LH2, part_bytes=1 << 40)
    parts = solve_file(LH2, part_bytes=1 << 20)
    assert [d.name for d in parts.devices] == [d.name for d in whole.devices]
    assert parts.duration_s == whole.duration_s and parts.warnings == whole.warnings
    for a, b in zip(whole.devices, parts.devices):
        assert len(a.sol.t) == len(b.sol.t) and a.t_span == b.t_span and a.stations_seen == b.stations_seen
        assert abs(int(a.sol.valid.sum()) - int(b.sol.valid.sum())) <= 2
        v = a.sol.valid & b.sol.valid
        d_mm = 1e3 * np.linalg.norm(a.sol.T_world_obj[v, :3, 3] - b.sol.T_world_obj[v, :3, 3], axis=1)
        assert np.median(d_mm) < 0.05 and np.percentile(d_mm, 95) < 0.5, (np.median(d_mm), d_mm.max())
        assert len(a.imu[0]) == len(b.imu[0]) and np.abs(a.imu[0] - b.imu[0]).max() < 1e-3
        assert a.reference[1].shape == b.reference[1].shape
        assert np.abs(a.reference[1] - b.reference[1]).max() < 1e-3
