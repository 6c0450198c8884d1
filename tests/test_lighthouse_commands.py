"""`scanmap lighthouse info|solve` on the shared captures and recordings."""
from __future__ import annotations

import json
import shutil

import numpy as np

from scanmap.cli import main
from scanmap.session import read_poses_csv


def test_info_pcap_json(lh, capsys):
    assert main(["lighthouse", "info", f"pcap://{lh / 'lh2_test_cal.pcap.gz'}", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    (s,) = out["streams"]
    assert s["serial"] == "LHR-EA80BDA9" and s["sensors"] == 24 and s["lh2_channels"] == [6, 10]
    assert 235 < s["imu_hz"] < 265
    assert set(s["calibration"]) == {"6", "10"}           # JSON object keys


def test_info_rec_text(lh, capsys):
    assert main(["lighthouse", "info", str(lh / "lh2_test_cal.rec.gz")]) == 0
    out = capsys.readouterr().out
    assert "truncated" in out and "T20" in out and "base station ch10" in out


def test_solve_rec_one_device(lh, tmp_path, capsys):
    out = tmp_path / "poses.csv"
    assert main(["lighthouse", "solve", str(lh / "lh1_test_cal.rec.gz"), "--device", "T20", "-o", str(out)]) == 0
    s = read_poses_csv(out)
    assert len(s) > 400 and s.valid.mean() > 0.95
    assert np.allclose(np.median(s.positions[s.valid], axis=0), [1.2555, 0.2022, 0.6197], atol=0.01)
    q = (tmp_path / "poses.quality.csv").read_text().splitlines()
    assert q[0] == "t,rms_rad,sensors,measurements,stations,rejected" and len(q) == len(s) + 1


def test_solve_pcap_and_several_devices(lh, tmp_path):
    assert main(["lighthouse", "solve", f"pcap://{lh / 'lh2_test_cal.pcap.gz'}", "-o", str(tmp_path / "p.csv")]) == 0
    s = read_poses_csv(tmp_path / "p.csv")
    assert s.valid.mean() > 0.95 and s.t[0] > 1e9          # capture time stamps
    cut = tmp_path / "yank.rec.gz"
    raw = (lh / "index-yank-up-down.rec.gz").read_bytes()
    cut.write_bytes(raw[: len(raw) // 4])                   # truncated copy, calibration beside it
    shutil.copy(lh / "index-yank-up-down.rec.gz.json", str(cut) + ".json")
    assert main(["lighthouse", "solve", str(cut), "-o", str(tmp_path / "y" / "poses.csv")]) == 0
    assert read_poses_csv(tmp_path / "y" / "poses.csv").valid.sum() > 20


def test_solve_errors_are_one_line(lh, tmp_path, capsys):
    rec = tmp_path / "lone.rec.gz"                          # a recording without its calibration beside it
    shutil.copy(lh / "lh2_test_cal.rec.gz", rec)
    assert main(["lighthouse", "solve", str(rec), "-o", str(tmp_path / "x.csv")]) == 2
    assert "calibration not found" in capsys.readouterr().err
    assert main(["lighthouse", "solve", str(rec), "--calibration", str(tmp_path / "no.json"),
                 "-o", str(tmp_path / "x.csv")]) == 2
    assert "calibration not found" in capsys.readouterr().err
    assert main(["lighthouse", "solve", str(tmp_path / "nothing.txt"), "-o", str(tmp_path / "x.csv")]) == 2
    assert "unknown source" in capsys.readouterr().err


def test_solve_rf_capture_without_calibration_and_merit(lh, tmp_path, capsys):
    """The Watchman RF capture has no calibration file: its one base station is the world frame."""
    out = tmp_path / "wm.csv"
    assert main(["lighthouse", "solve", f"pcap://{lh / 'tracker-gen2-buttons.pcap.gz'}", "-o", str(out)]) == 0
    err = capsys.readouterr().err
    assert "world = frame of base station ch15" in err and "usable with care" in err
    s = read_poses_csv(out)
    assert s.valid.sum() > 120
    # a tracker lying still about 3.2 m in front of the station: millimetre spread across, more along the view
    p = s.positions[s.valid]
    assert 3.0 < np.median(np.linalg.norm(p, axis=1)) < 3.4
    assert np.all(np.std(p, axis=0) < 0.05)
    m = json.loads(out.with_suffix(".merit.json").read_text())
    assert m["stations_used"] == ["ch15"] and m["valid_share"] > 0.8 and m["verdict"] == "usable with care"
    assert main(["lighthouse", "info", str(lh / "tracker-gen2-buttons.pcap.gz"), "--merit", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["merit"][0]["device"] == "WM" and info["merit"][0]["valid"] == m["valid"]


def test_solve_imu_rate(lh, tmp_path, capsys):
    out = tmp_path / "imu.csv"
    assert main(["lighthouse", "solve", f"pcap://{lh / 'tracker-gen2-buttons.pcap.gz'}", "--imu", "-o", str(out)]) == 0
    s = read_poses_csv(out)
    dt = np.median(np.diff(s.t))
    assert 0.003 < dt < 0.005                                # the Watchman's 250 Hz IMU, not the 54 Hz rotor
    assert s.valid.sum() > 600
    p = s.positions[s.valid]
    assert np.all(np.std(p, axis=0) < 0.05)
