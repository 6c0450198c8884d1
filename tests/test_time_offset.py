"""Camera-to-tracker time offset: recovered from relative rotations; unobservable without rotation."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipelines.time_offset import fit_offset
from scanmap import geometry
from scanmap.session import PoseStream


def _stream(rate, turning=True, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(0, 20, 1 / rate)
    if turning:   # a hand-held camera: angular velocity changing over seconds (up to ~40 deg/s)
        ang = np.stack([0.3 * np.sin(2 * np.pi * t / f + rng.uniform(0, 6)) for f in (3.1, 4.3, 5.7)], axis=1)
    else:
        ang = np.zeros((len(t), 3))
    T = geometry.make_T(Rotation.from_rotvec(ang).as_matrix(), np.c_[0.2 * t, np.zeros((len(t), 2))])
    return PoseStream(t, T, np.ones(len(t), bool))


@pytest.mark.parametrize("offset_ms", [-80.0, -23.0, 37.0, 80.0])
def test_offset_recovered_from_relative_rotations(offset_ms):
    rng = np.random.default_rng(int(offset_ms) + 200)
    rate = float(rng.choice([30.0, 120.0, 250.0]))
    stream = _stream(rate, seed=int(offset_ms) + 207)
    R_tc = Rotation.from_euler("xyz", [90, 0, 30], degrees=True).as_matrix()
    t_f = np.arange(1.0, 19.0, 0.2)
    pairs = np.array([(i, i + k) for k in (1, 2) for i in range(len(t_f) - k)])
    # "registration": the true relative camera rotations (frames taken at stamp + offset), 0.05 deg noise
    T_true = stream.at(t_f + offset_ms / 1000)[0]
    Rc = T_true[:, :3, :3] @ R_tc
    R_meas = np.swapaxes(Rc[pairs[:, 0]], 1, 2) @ Rc[pairs[:, 1]]
    R_meas = Rotation.from_rotvec(rng.normal(0, np.radians(0.05), (len(pairs), 3))).as_matrix() @ R_meas
    R_meas[3] = Rotation.from_euler("z", 4, degrees=True).as_matrix() @ R_meas[3]     # a failed registration
    fit = fit_offset(stream, t_f[pairs[:, 0]], t_f[pairs[:, 1]], R_tc, R_meas)
    print(rate, offset_ms, 1000 * fit.offset_s, 1000 * fit.sigma_s, fit.halves_s)
    assert abs(fit.offset_s - offset_ms / 1000) < 0.003 and fit.sigma_s < 0.003
    assert not fit.keep[3]
    assert abs(fit.halves_s[0] - fit.halves_s[1]) < 0.005


def test_no_rotation_reveals_no_offset():
    stream = _stream(250.0, turning=False)
    t_f = np.arange(1.0, 19.0, 0.2)
    pairs = np.array([(i, i + 1) for i in range(len(t_f) - 1)])
    R_meas = np.tile(np.eye(3), (len(pairs), 1, 1))
    fit = fit_offset(stream, t_f[pairs[:, 0]], t_f[pairs[:, 1]], np.eye(3), R_meas)
    assert not np.isfinite(fit.sigma_s) or fit.sigma_s > 0.01
