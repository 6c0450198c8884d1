"""Hand-eye / robot-world calibration on synthetic stations with known X = T_tool_tracker, Y = T_base_vr."""
import json
import math

import numpy as np
import pytest

from calib_synth import handeye_samples
from pipelines.calibration import handeye as he
from pipelines.calibration.stations import format_stations_csv, generate_stations
from scanmap import geometry as g
from scanmap.cli import main
from scanmap.config import HandEyeConfig
from scanmap.errors import ScanmapError


def errors(res_X, res_Y, X, Y):
    ex, ax = g.pose_error(X, res_X)
    ey, ay = g.pose_error(Y, res_Y)
    return 1e3 * ex, math.degrees(ax), 1e3 * ey, math.degrees(ay)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("outlier", [None, "station", "during"])
def test_twenty_stations_meet_the_target(seed, outlier):
    s, X, Y = handeye_samples(seed, n_stations=20, outlier_station=None if outlier is None else 7,
                              outlier_mode=outlier or "station")
    st = he.average_stations(s)
    res = he.calibrate(st, HandEyeConfig())
    mx, dx, my, dy = errors(res.T_tool_tracker, res.T_base_vr, X, Y)
    assert dx <= 0.05 and dy <= 0.05
    assert mx <= 1.0 and my <= 1.0
    if outlier == "station":
        # the shifted station is found and named, and only that one
        assert res.outlier.tolist() == [i == 7 for i in range(20)]
        assert res.residual_mm[7] > 5.0
    if outlier == "during":
        # a jump in the last readings of a station: those readings are dropped, the spread is reported
        assert st.n_readings[7] == 6 and st.spread_mm[7] > 10.0
        assert any("station 7" in n for n in res.notes)


def test_refinement_beats_closed_form_on_translation_with_few_stations():
    errs = {"shah": [], "park": [], "refined": []}
    for seed in range(10):
        s, X, Y = handeye_samples(100 + seed, n_stations=6, readings=1)
        st = he.average_stations(s)
        for m in ("shah", "park"):
            Xc, Yc = he.closed_form(st.T_base_tool, st.T_vr_tracker, m)
            mx, _, my, _ = errors(Xc, Yc, X, Y)
            errs[m].append(mx + my)
        res = he.calibrate(st, HandEyeConfig(closed_form="shah", robust=False))
        mx, _, my, _ = errors(res.T_tool_tracker, res.T_base_vr, X, Y)
        errs["refined"].append(mx + my)
    mean = {k: float(np.mean(v)) for k, v in errs.items()}
    assert mean["refined"] < mean["shah"] and mean["refined"] < mean["park"], mean


def test_closed_forms_agree_on_noise_free_data():
    s, X, Y = handeye_samples(3, n_stations=8, readings=1, sigma_mm=0.0, sigma_deg=0.0)
    for m in he.CLOSED_FORM_METHODS:
        Xc, Yc = he.closed_form(s.T_base_tool, s.T_vr_tracker, m)
        mx, dx, my, dy = errors(Xc, Yc, X, Y)
        assert mx < 0.01 and my < 0.01 and dx < 1e-3 and dy < 1e-3, m


def test_cli_round_trip(tmp_path):
    s, X, Y = handeye_samples(4, n_stations=12, outlier_station=2)
    csv = tmp_path / "samples.csv"
    text = he.format_samples_csv(s)
    # a NaN row and a malformed row are skipped with a warning, not a traceback
    lines = text.splitlines()
    lines.insert(5, "3," + ",".join(["nan"] * 14))
    lines.insert(6, "3,1,2")
    csv.write_text("\n".join(lines) + "\n")
    out = tmp_path / "cal.json"
    assert main(["calibrate", "hand-eye", str(csv), "-o", str(out)]) == 0
    cal = json.loads(out.read_text())
    mx, dx, my, dy = errors(np.array(cal["T_tool_tracker"]), np.array(cal["T_base_vr"]), X, Y)
    assert mx < 1.0 and my < 1.0 and dx < 0.05 and dy < 0.05
    assert len(cal["per_station"]) == 12
    bad = [p["station"] for p in cal["per_station"] if p["outlier"]]
    assert bad == ["2"]
    assert cal["residual_mm"] < 0.5


def test_bad_input_gives_one_line_errors(tmp_path, capsys):
    f = tmp_path / "s.csv"
    f.write_text("station,robot_tx\n1,2\n")
    assert main(["calibrate", "hand-eye", str(f), "-o", str(tmp_path / "c.json")]) == 2
    err = capsys.readouterr().err
    assert "robot_ty" in err and "Traceback" not in err
    with pytest.raises(ScanmapError, match="at least 3 stations"):
        s, _, _ = handeye_samples(0, n_stations=2)
        he.calibrate(he.average_stations(s), HandEyeConfig())


def test_stations_lie_in_the_volume_element_and_look_at_the_centre(tmp_path):
    c = np.array([0.1, 0.2, 0.3])
    T = generate_stations(50, c, (0.5, 0.6), (-30, 30), (10, 50), tilt_deg=20, roll_deg=60, seed=1)
    d = T[:, :3, 3] - c
    r = np.linalg.norm(d, axis=1)
    assert np.all((r >= 0.5 - 1e-9) & (r <= 0.6 + 1e-9))
    az = np.degrees(np.arctan2(d[:, 1], d[:, 0]))
    el = np.degrees(np.arcsin(d[:, 2] / r))
    assert np.all((az >= -30 - 1e-6) & (az <= 30 + 1e-6)) and np.all((el >= 10 - 1e-6) & (el <= 50 + 1e-6))
    # tool z within the tilt of the inward normal; rotations span far more than the translations do
    cosang = np.einsum("ni,ni->n", T[:, :3, 2], -d / r[:, None])
    assert np.all(np.degrees(np.arccos(np.clip(cosang, -1, 1))) <= 20 + 1e-6)
    assert np.allclose(np.linalg.det(T[:, :3, :3]), 1)
    out = tmp_path / "st.csv"
    assert main(["calibrate", "stations", "-o", str(out), "-n", "7", "--seed", "2"]) == 0
    rows = out.read_text().splitlines()
    assert rows[0].startswith("station,tx,ty,tz,qx,qy,qz,qw") and len(rows) == 8
    assert format_stations_csv(T[:2]).count("\n") == 3
