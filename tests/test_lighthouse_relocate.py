"""A base station moved while recording: dropped from the residuals, its pose solved again from the poses the
other stations give, readmitted (solver.CycleSolver._relocate); simulated moves and tracker-lh-move."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from devices.lighthouse import lh2
from devices.lighthouse.basestation import BaseStation, load_basestations
from devices.lighthouse.model import TrackedObject
from devices.lighthouse.solver import SolverConfig, solve_measurements
from scanmap.geometry import make_T, transform_points

LH = Path(__file__).resolve().parents[2] / "shared" / "data" / "lighthouse"
if not LH.exists():
    LH = Path("/work/shared/data/lighthouse")
CAL2 = np.array([[0.0, -0.047, 0.15, 2.37, -0.0044, 0.48, -0.18], [-0.0074, 0.046, 0.33, 2.71, -0.0036, 0.97, -0.22]])


def _scene(seed=3):
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(24, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    obj = TrackedObject("SIM", "SIM", 0.07 * d, d, np.eye(4))
    stations = []
    for k, (pos, yaw) in enumerate((([2.0, 0.0, 2.0], 90), ([-2.0, 0.5, 2.2], -90), ([0.3, 2.2, 2.4], 180),
                                    ([-0.2, -2.3, 2.3], 0))):
        R = Rotation.from_euler("zx", [yaw, 60], degrees=True).as_matrix()
        stations.append(BaseStation(k, k, 0, make_T(R, np.array(pos, float)), CAL2.copy(), 2))
    return obj, stations


def _pose(s: float) -> np.ndarray:
    """The object's true pose at time s: walked through the room, turning."""
    R = Rotation.from_euler("xyz", [25 * np.sin(0.7 * s), 40 * np.sin(0.4 * s), 60 * s], degrees=True)
    return make_T(R.as_matrix(), np.array([0.4 * np.sin(0.5 * s), 0.3 * np.cos(0.6 * s), 1.0 + 0.1 * np.sin(s)]))


def _measure(obj, stations_at, n_cycles, noise=2e-4, seed=5):
    """Angles of the object (`_pose`) cycle by cycle, each sweep at its own time in the 20 ms cycle;
    `stations_at(i)` the true stations at cycle i. Returns the measurements (t, lh, sensor, axis, angle)
    and the true poses at the cycles' middles (n,4,4)."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n_cycles):
        for k, st in enumerate(stations_at(i)):
            for ax in (0, 1):
                tt = i * 0.02 + 0.001 + 0.004 * k + 0.002 * ax
                T = _pose(tt)
                pw, nw = transform_points(T, obj.points), obj.normals @ T[:3, :3].T
                idx = np.flatnonzero(np.einsum("ij,ij->i", nw, st.T_world_lh[:3, 3] - pw) > 0.2)
                a = lh2.reproject_axis(transform_points(st.T_lh_world, pw[idx]), st.cal[ax], ax)
                out.append((np.full(len(idx), tt), np.full(len(idx), k), idx, np.full(len(idx), ax),
                            a + rng.normal(0, noise, len(idx))))
    return tuple(np.concatenate([o[i] for o in out]) for i in range(5))


def _moved(st: BaseStation, dp, deg) -> BaseStation:
    T = st.T_world_lh.copy()
    T[:3, :3] = Rotation.from_euler("z", deg, degrees=True).as_matrix() @ T[:3, :3]
    T[:3, 3] += dp
    return BaseStation(st.index, st.channel, st.id, T, st.cal, st.gen)


def test_a_moved_station_is_relocalised_and_readmitted_and_moved_back_to_its_calibration():
    obj, stations = _scene()
    moved = stations[:2] + [_moved(stations[2], [0.35, -0.2, 0.05], 12.0)] + stations[3:]
    # cycles 0-99 in place, 100-299 moved (the calibration is wrong there), 300-399 back in place
    meas = _measure(obj, lambda i: moved if 100 <= i < 300 else stations, 400)
    cfg = SolverConfig(cycle_s=0.02)
    sol = solve_measurements(obj, stations, *meas, cfg)
    kinds = [(k, kind) for _, k, kind, _ in sol.station_events]
    assert kinds == [(2, "dropped"), (2, "relocalised"), (2, "readmitted")] * 2, kinds
    t_ev = [t for t, *_ in sol.station_events]
    # relocalised within a second of the move (3 s: a loaded machine's wall-clock cap on the fit), readmitted
    # a few cycles later
    assert 2.0 <= t_ev[0] < 2.1 and t_ev[1] - t_ev[0] < 3.0 and t_ev[2] - t_ev[1] < 0.5, t_ev
    (t1, k1, T1), (t2, k2, T2) = sol.station_poses
    assert np.linalg.norm(T1[:3, 3] - moved[2].T_world_lh[:3, 3]) < 0.01                  # the new place, to 1 cm
    assert np.degrees(np.linalg.norm(Rotation.from_matrix(T1[:3, :3] @ moved[2].T_world_lh[:3, :3].T).as_rotvec())) < 0.3
    assert np.array_equal(T2, stations[2].T_world_lh)                # moved back: the calibration's pose again
    # four stations in use but for the cycles between a move and its relocalisation
    n3 = np.mean(sol.stations[sol.valid] == 4)
    T_true = np.stack([_pose(t) for t in sol.t[sol.valid]])
    err = np.linalg.norm(sol.T_world_obj[sol.valid, :3, 3] - T_true[:, :3, 3], axis=1)
    assert sol.valid.mean() > 0.97 and n3 > 0.7 and np.median(err) < 1e-3 and err.max() < 0.01, (n3, np.median(err))


def test_without_relocalising_the_moved_station_stays_out():
    obj, stations = _scene()
    moved = stations[:2] + [_moved(stations[2], [0.35, -0.2, 0.05], 12.0)] + stations[3:]
    meas = _measure(obj, lambda i: moved if i >= 100 else stations, 250)
    sol = solve_measurements(obj, stations, *meas, SolverConfig(cycle_s=0.02, relocate_cycles=0))
    assert [kind for _, _, kind, _ in sol.station_events] == ["dropped"] and not sol.station_poses


@pytest.mark.skipif(not (LH / "tracker-lh-move.pcap.gz").exists(), reason="shared lighthouse data missing")
def test_tracker_lh_move_station_relocalised_while_away_and_back_in_place():
    """tracker-lh-move: station ch0 stands 0.37 m / 21 deg from its calibration pose for the first 14 s, then is
    moved into place. Relocalised 0.5 s after being dropped (3 s: a loaded machine's wall-clock cap on the fit); its poses with four stations agree with
    the three others' alone; back in place it gets the calibration's pose again."""
    from devices.lighthouse.model import object_from_config
    from devices.lighthouse.pcap import replay_pcap
    from devices.lighthouse.replay import measurements_from_stream
    cap = replay_pcap(LH / "tracker-lh-move.pcap.gz")
    stations = load_basestations(LH / "tracker-lh-move.pcap.gz.json")
    (d,) = [d for d in cap.devices.values() if d.config is not None]
    obj = object_from_config(d.name, d.config)
    meas = measurements_from_stream(d, stations, obj)
    ch0 = [i for i, b in enumerate(stations) if b.channel == 0][0]
    base = solve_measurements(obj, stations, *meas, SolverConfig(cycle_s=0.02, relocate_cycles=0))
    sol = solve_measurements(obj, stations, *meas, SolverConfig(cycle_s=0.02))
    assert [(k, kind) for _, k, kind, _ in sol.station_events] == [(ch0, "dropped"), (ch0, "relocalised"),
                                                                     (ch0, "readmitted")] * 2
    t0 = meas[0].min()
    t_ev = [t - t0 for t, *_ in sol.station_events]
    assert t_ev[1] - t_ev[0] < 3.0 and 13.5 < t_ev[3] < 15.0, t_ev
    (_, _, T1), (_, _, T2) = sol.station_poses
    assert np.linalg.norm(T1[:3, 3] - stations[ch0].T_world_lh[:3, 3]) > 0.2
    assert np.array_equal(T2, stations[ch0].T_world_lh)
    m = base.valid & sol.valid & (sol.t > t0 + 1.5) & (sol.t < t0 + 10.0)
    assert np.median(sol.stations[m]) == 4 and np.median(base.stations[m]) == 3
    dd = np.linalg.norm(base.T_world_obj[m, :3, 3] - sol.T_world_obj[m, :3, 3], axis=1)
    assert np.median(dd) < 0.5e-3 and np.percentile(dd, 95) < 1.5e-3, (np.median(dd), np.percentile(dd, 95))
    assert sol.valid.mean() >= base.valid.mean() - 0.005
