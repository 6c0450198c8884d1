"""Issue 19 reproducers: overflowing numbers, huge quaternions, degenerate CSVs, bit-flipped recordings."""
from __future__ import annotations

import gzip
import shutil

import numpy as np
import pytest

from bad_input import cli_error, write_session
from scanmap import geometry
from scanmap.errors import ScanmapError
from scanmap.session import POSES_HEADER, open_session, read_poses_csv


def test_unit_quaternions_survive_huge_components():
    q = np.array([[0.0, 0.0, 3e200, 3e200], [1e-300, 0, 0, 1e-300], [0, 0, 0, 2.0]])
    u = geometry.unit_quaternions(q)
    assert np.allclose(np.linalg.norm(u, axis=1), 1)
    assert np.allclose(u[0], [0, 0, np.sqrt(0.5), np.sqrt(0.5)])
    T = geometry.T_from_pose7(np.zeros((3, 3)), q)
    assert np.all(np.isfinite(T))
    for bad in ([0, 0, 0, 0], [np.inf, 0, 0, 1], [np.nan, 0, 0, 1]):
        with pytest.raises(ScanmapError, match="quaternion"):
            geometry.T_from_pose7(np.zeros(3), np.array(bad, float))


def _pose_rows(n, q="0,0,0,1", p="0,0,1", t0=0.0, dt=0.01):
    return "".join(f"{t0 + i * dt:.6f},{p},{q},1\n" for i in range(n))


def test_poses_csv_huge_quaternions_and_positions(tmp_path):
    f = tmp_path / "poses.csv"
    f.write_text(POSES_HEADER + "\n" + _pose_rows(5, q="0,0,1e200,1e200") + _pose_rows(3, p="1e300,0,0", t0=1.0))
    s = read_poses_csv(f)
    assert len(s) == 5 and np.all(np.isfinite(s.T_tracking_tracker))
    assert np.allclose(geometry.rotation_angle(s.T_tracking_tracker[:, :3, :3]), np.pi / 2)


def test_session_with_poses_at_1e300_reconstructs_or_fails_cleanly(tmp_path, capsys):
    s = write_session(tmp_path / "s")
    (s / "poses.csv").write_text(POSES_HEADER + "\n" + _pose_rows(100, p="1e300,1e300,1e300"))
    sess = open_session(s)
    assert len(sess.poses) == 0      # every row was corrupt: skipped with a warning
    from scanmap.cli import main
    rc = main(["info", str(s)])
    assert rc in (0, 2) and "Traceback" not in capsys.readouterr().err


# ---- tracker-check ----

def test_tracker_check_header_only_and_few_linear_samples(tmp_path, capsys):
    f = tmp_path / "poses.csv"
    f.write_text(POSES_HEADER + "\n")
    err = cli_error(capsys, ["tracker-check", f, "-o", tmp_path / "o", "--no-plots"])
    assert "poses" in err
    for n in (20, 25, 35, 50):
        rng = np.random.default_rng(n)
        rows = "".join(f"{i * 0.01:.6f},{0.001 * i + rng.normal(0, 1e-4):.6f},0,1,0,0,0,1,1\n" for i in range(n))
        f.write_text(POSES_HEADER + "\n" + rows)
        rc = __import__("scanmap.cli", fromlist=["main"]).main(
            ["tracker-check", str(f), "-o", str(tmp_path / "o"), "--no-plots", "--motion", "linear"])
        e = capsys.readouterr().err
        assert rc in (0, 1, 2) and "Traceback" not in e, e


def test_tracker_check_huge_time_gap_is_bounded(tmp_path, capsys):
    import tracemalloc

    from pipelines.tracker_check import check_poses
    from scanmap.config import TrackerCheckConfig

    rng = np.random.default_rng(1)
    t = np.concatenate([np.arange(200) * 0.004, 1e9 + np.arange(200) * 0.004])
    T = geometry.make_T(np.eye(3)[None].repeat(400, 0), rng.normal(0, 1e-4, (400, 3)) + [0, 0, 1])
    tracemalloc.start()
    try:
        try:
            check_poses(t, T, np.ones(400, bool), TrackerCheckConfig())
        except ScanmapError:
            pass
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 200e6, peak


# ---- hand-eye ----

def _he_csv(tmp_path, rows):
    from pipelines.calibration.handeye import SAMPLES_HEADER
    f = tmp_path / "s.csv"
    f.write_text(",".join(SAMPLES_HEADER) + "\n" + "".join(rows))
    return f


def test_hand_eye_huge_field_huge_quaternion_huge_position(tmp_path, capsys):
    from calib_synth import handeye_samples
    from pipelines.calibration import handeye as he

    f = _he_csv(tmp_path, ["1," + "7" * 140000 + "\n"])
    cli_error(capsys, ["calibrate", "hand-eye", f, "-o", tmp_path / "c.json"])
    s, _, _ = handeye_samples(2, n_stations=8, readings=1)
    text = he.format_samples_csv(s).splitlines()
    cols = text[1].split(",")
    cols[4:8] = [str(float(c) * 1e200) for c in cols[4:8]]           # the same rotation, scaled
    text[1] = ",".join(cols)
    (tmp_path / "q.csv").write_text("\n".join(text) + "\n")
    parsed = he.parse_samples_csv((tmp_path / "q.csv").read_text())
    assert np.allclose(parsed.T_base_tool[0], s.T_base_tool[0], atol=1e-9)
    cols = text[2].split(",")
    cols[1:4] = ["1e300"] * 3
    text[2] = ",".join(cols)
    (tmp_path / "p.csv").write_text("\n".join(text) + "\n")
    assert len(he.parse_samples_csv((tmp_path / "p.csv").read_text()).station) == len(s.station) - 1
    for v in ("1e300",):
        rows = [",".join([str(i)] + [v] * 3 + ["0", "0", "0", "1"] + [v] * 3 + ["0", "0", "0", "1"]) + "\n" for i in range(5)]
        cli_error(capsys, ["calibrate", "hand-eye", _he_csv(tmp_path, rows), "-o", tmp_path / "c.json"])


def test_hand_eye_header_inside_an_open_quote_is_one_line(tmp_path, capsys):
    """Hand-eye fuzz: a quote before the header made the header one field holding every line of the file,
    and the 'header lacks column' message held them all. The CLI folds any error message to one line too."""
    from pipelines.calibration import handeye as he

    text = '"' + "\n".join(_seed_rows()) + "\n"
    with pytest.raises(ScanmapError, match="header lacks column 'station'") as exc:
        he.parse_samples_csv(text, "q.csv")
    assert "\n" not in str(exc.value) and len(str(exc.value)) < 300
    f = tmp_path / "q.csv"
    f.write_text(text)
    err = cli_error(capsys, ["calibrate", "hand-eye", f, "-o", tmp_path / "c.json"])
    assert not any(line.startswith("0,0.33") for line in err.splitlines()), err


def test_hand_eye_identical_stations_is_an_error(tmp_path, capsys):
    from calib_synth import handeye_samples
    from pipelines.calibration import handeye as he

    s, _, _ = handeye_samples(3, n_stations=10, readings=1, sigma_mm=0, sigma_deg=0)
    text = he.format_samples_csv(s).splitlines()
    first = text[1].split(",", 1)[1]
    rows = [f"{i},{first}\n" for i in range(10)]
    err = cli_error(capsys, ["calibrate", "hand-eye", _he_csv(tmp_path, rows), "-o", tmp_path / "c.json"])
    assert "rotation" in err
    # one axis only: the translation along it is not observable
    T = s.T_base_tool[:1].repeat(10, 0).copy()
    from scipy.spatial.transform import Rotation
    T[:, :3, :3] = Rotation.from_rotvec(np.outer(np.linspace(0, 1, 10), [0, 0, 1])).as_matrix() @ T[0, :3, :3]
    with pytest.raises(ScanmapError, match="one axis"):
        he.check_rotation_spread(T)


def _count_residual_evaluations(monkeypatch, *modules):
    """A list that grows by one at each residual evaluation of ``least_squares`` in ``modules``."""
    from scipy.optimize import least_squares
    calls = []

    def counted(fun, *args, **kw):
        return least_squares(lambda x: (calls.append(1), fun(x))[1], *args, **kw)
    for m in modules:
        monkeypatch.setattr(m, "least_squares", counted)
    return calls


def _seed_rows():
    from calib_synth import handeye_samples
    from pipelines.calibration import handeye as he

    s, _, _ = handeye_samples(5, n_stations=6, readings=2)       # the hand-eye fuzz seed
    return he.format_samples_csv(s).splitlines()


def test_hand_eye_station_metres_off_is_set_aside_in_bounded_work(monkeypatch):
    """The slow hand-eye fuzz case: a field ``393`` inserted into station 1's first reading (tracker_tz =
    393 m, its quaternion shifted). The closed forms land 23-126 m off; the robust refinement then crawled
    for 1200 evaluations plus 12 per Jacobian (~15000 residuals, 5.5 s CPU) without converging. Now at most
    MAX_REFINE_NFEV per refinement, the station is set aside and the answer is the one without it."""
    from pipelines.calibration import handeye as he
    from scanmap.config import HandEyeConfig

    rows = _seed_rows()
    cols = rows[3].split(",")
    rows[3] = ",".join(cols[:10] + ["393"] + cols[10:])
    calls = _count_residual_evaluations(monkeypatch, he)
    res = he.calibrate(he.average_stations(he.parse_samples_csv("\n".join(rows) + "\n")), HandEyeConfig())
    assert len(calls) <= (he.MAX_GROSS_DROPS + 2) * 13 * he.MAX_REFINE_NFEV, len(calls)
    assert list(res.outlier) == [False, True, False, False, False, False]
    assert any("station 1 excluded" in n and "did not converge" in n for n in res.notes), res.notes
    clean = [r for r in _seed_rows() if not r.startswith("1,")]
    ref = he.calibrate(he.average_stations(he.parse_samples_csv("\n".join(clean) + "\n")), HandEyeConfig())
    dp, da = geometry.pose_error(res.T_tool_tracker, ref.T_tool_tracker)
    assert dp < 1e-5 and da < 1e-4, (dp, da)      # metres, radians: the least-squares tolerance


def test_hand_eye_refinement_that_does_not_converge_is_an_error(monkeypatch, recwarn):
    """Two stations far off (a quarter of six allows one to be set aside): a one-line error naming the
    worst station after a bounded amount of work, not a fit that crawls or an answer metres off (and no
    numpy RuntimeWarning from a closed form that fails on it: the CLI would print it over two lines)."""
    from pipelines.calibration import handeye as he
    from scanmap.config import HandEyeConfig

    rows = _seed_rows()
    for i, z in ((3, "393"), (7, "-250")):
        cols = rows[i].split(",")
        rows[i] = ",".join(cols[:10] + [z] + cols[10:])
    calls = _count_residual_evaluations(monkeypatch, he)
    with pytest.raises(ScanmapError, match="did not converge") as exc:
        he.calibrate(he.average_stations(he.parse_samples_csv("\n".join(rows) + "\n")), HandEyeConfig())
    assert "\n" not in str(exc.value) and "station" in str(exc.value)
    assert len(calls) <= (he.MAX_GROSS_DROPS + 2) * 13 * he.MAX_REFINE_NFEV, len(calls)
    assert not [w for w in recwarn if issubclass(w.category, RuntimeWarning)], [str(w.message) for w in recwarn]


def test_hand_eye_many_stations_closed_forms_see_a_bounded_subset(monkeypatch):
    """OpenCV's hand-eye closed forms take every pair of stations: 240 stations cost 2.6 s, 2000 several
    minutes (a robot logging a station per reading). They now get at most MAX_HAND_EYE_STATIONS evenly
    spread stations (the refinement uses all); grouping the readings by station is one pass."""
    import cv2

    from calib_synth import handeye_samples
    from pipelines.calibration import handeye as he
    from scanmap.config import HandEyeConfig

    seen = []
    real = cv2.calibrateHandEye

    def counted(R_g, *args, **kw):
        seen.append(len(R_g))
        return real(R_g, *args, **kw)
    monkeypatch.setattr(cv2, "calibrateHandEye", counted)
    s, X, _ = handeye_samples(1, n_stations=100, readings=1)
    stations = he.average_stations(s)
    res = he.calibrate(stations, HandEyeConfig())
    assert seen and max(seen) <= he.MAX_HAND_EYE_STATIONS, seen
    assert len(res.station) == 100 and geometry.pose_error(res.T_tool_tracker, X)[0] < 3e-4
    monkeypatch.setattr(he, "MAX_HAND_EYE_STATIONS", 100)             # the closed forms on every station
    full = he.calibrate(stations, HandEyeConfig())
    assert max(seen) == 100
    dp, da = geometry.pose_error(res.T_tool_tracker, full.T_tool_tracker)
    assert dp < 1e-6 and da < 1e-6, (dp, da)        # only the start changed: the same refined answer


# ---- probed points ----

def _post_and_ball():
    ang = np.radians([0, 90, 180, 270, 45, 135, 225, 315])
    post = np.c_[0.06 * np.cos(ang), 0.06 * np.sin(ang), np.r_[np.full(4, -0.4), np.full(4, 0.35)]] + [1.0, 0.5, 0.6]
    d = np.random.default_rng(4).normal(size=(8, 3))
    return post, [0.3, 0.3, 1.0] + 0.1 * d / np.linalg.norm(d, axis=1, keepdims=True)


def test_probe_points_far_apart_fail_in_bounded_work(monkeypatch):
    """Probe fuzz: one coordinate's leading digits lost or gained (``2426`` for ``0.542426``, ``7106`` for
    ``0.907106``) made the cylinder fit run scipy's 500 evaluations from each of its three axes, the sphere
    fit 400 (1.3 s CPU alone, 14 s under the fuzz harness's tracemalloc). Now MAX_FIT_NFEV per fit, then
    a one-line error naming the shape and the points' extent."""
    from pipelines.calibration import pivot, probe

    calls = _count_residual_evaluations(monkeypatch, probe, pivot)
    post, ball = _post_and_ball()
    assert abs(probe.cylinder_from_points(post).radius - 0.06) < 1e-6      # the good ones still fit
    assert abs(probe.sphere_from_points(ball).radius - 0.1) < 1e-6
    post[7, 1], ball[2, 2] = 2426.0, 7106.0
    calls.clear()
    with pytest.raises(ScanmapError, match="cylinder 'post': the fit did not converge .* span 2.43e\\+03 m"):
        probe.cylinder_from_points(post, "post")
    assert len(calls) <= 3 * 6 * pivot.MAX_FIT_NFEV, len(calls)        # 3 axes, 5 parameters + 1 per step
    calls.clear()
    with pytest.raises(ScanmapError, match="sphere fit: no convergence .* span 7.11e\\+03 m"):
        probe.sphere_from_points(ball)
    assert len(calls) <= 5 * pivot.MAX_FIT_NFEV, len(calls)             # 4 parameters + 1 per step


def test_probe_row_with_two_coordinates_is_a_bad_row():
    """Probe fuzz: ``wall,plane,0.0,0.0`` (a field lost) reached np.array of ragged rows (ValueError)."""
    from pipelines.calibration.probe import parse_points_csv

    with pytest.raises(ScanmapError, match="points:3: bad row 'wall,plane,0.0,0.0'"):
        parse_points_csv("object,kind,x,y,z\nwall,plane,2,0,0\nwall,plane,0.0,0.0\n", "points")


# ---- Lighthouse ----

def test_bit_flipped_sweep_plane_and_sensor(lh, tmp_path, capsys):
    """B lines whose plane is not 0/1 or whose sensor is out of range (bit flips in a real recording)."""
    src = lh / "lh2_test_cal.rec.gz"
    from devices.lighthouse.gzio import read_gzip_tolerant
    lines = read_gzip_tolerant(src).decode("utf-8", "replace").splitlines(keepends=True)
    k = 0
    for i, line in enumerate(lines):
        p = line.split()
        if len(p) >= 8 and p[2] == "B":
            if k % 3 == 0:
                p[6] = "5"           # plane
            elif k % 3 == 1:
                p[4] = "200"         # sensor
            lines[i] = " ".join(p) + "\n"
            k += 1
            if k > 60:
                break
    dst = tmp_path / "flip.rec.gz"
    dst.write_bytes(gzip.compress("".join(lines).encode()))
    shutil.copy(str(src) + ".json", str(dst) + ".json")
    from scanmap.cli import main
    rc = main(["lighthouse", "solve", str(dst), "-o", str(tmp_path / "p.csv")])
    err = capsys.readouterr().err
    assert rc in (0, 2) and "Traceback" not in err, err


def test_rec_lines_with_inf_fields_and_lh_pose_huge_quaternion(tmp_path):
    from devices.lighthouse.rec import parse_rec_text

    rec = parse_rec_text("0.1 T20 B inf 3 100 0 0.1\n0.2 T20 B 1 3 100 nan 0.1\n"
                         "0.3 T20 LH_POSE 1 2 3 1e200 0 0 1e200\n0.4 LH0 LH_POSE 1e300 0 0 1 0 0 0\n")
    assert rec.bad_lines == 3
    (T,) = rec.lh_poses.values()
    assert np.allclose(geometry.rotation_angle(T[:3, :3]), np.pi / 2)


def test_ifm_mirrored_unit_vectors_skip_the_model_not_the_frame():
    from devices.ifm.camera import decode_result
    from devices.ifm.chunks import encode_chunk, encode_result

    H, W = 12, 16
    iy, ix = np.indices((H, W), dtype=float)
    rays = np.stack([-(ix - 7.5) / 20, (iy - 5.5) / 20, np.ones((H, W))], -1)   # x mirrored: fx < 0
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    content = encode_result([encode_chunk(100, np.full((H, W), 1000, np.uint16)),
                             encode_chunk(223, rays.astype(np.float32))])
    f = decode_result(content)
    assert f.camera is None and f.depth_raw.shape == (H, W)
