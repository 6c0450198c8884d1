"""tracker-check on simulated streams with known jumps, spikes and frozen stretches."""
import json

import numpy as np
import pytest

from calib_synth import tracker_stream
from pipelines.tracker_check import check_poses, format_summary
from scanmap.cli import main
from scanmap.config import TrackerCheckConfig
from scanmap.session import PoseStream, write_poses_csv


def match(found, true, tol=0.05):
    missed = [a for a in true if not any(abs(a - f) < tol for f in found)]
    false = [f for f in found if not any(abs(f - a) < tol for a in true)]
    return missed, false


@pytest.mark.parametrize("motion", ["static", "linear"])
@pytest.mark.parametrize("jitter", [0.1, 0.5, 1.0])
def test_every_jump_and_frozen_stretch_found(motion, jitter):
    for seed in range(3):
        t, T, v, truth = tracker_stream(seed, duration_s=40, jitter_mm=jitter, motion=motion, n_steps=4,
                                        n_spikes=2, n_frozen=2)
        rep = check_poses(t, T, v, TrackerCheckConfig(), motion, 0.5 if motion == "linear" else None)
        true = [a for a, _ in truth["steps"] + truth["spikes"]]
        missed, false = match([e.t_start for e in rep.jumps], true)
        assert not missed and not false, (seed, missed, false)
        fm, ff = match([e.t_start for e in rep.frozen], [a for a, _ in truth["frozen"]], 0.02)
        assert not fm and not ff
        # frozen stretches last as long as they were made to
        got = sorted(e.t_end - e.t_start for e in rep.frozen)
        want = sorted(b - a for a, b in truth["frozen"])
        assert np.allclose(got, want, atol=0.03)
        assert not rep.fit_for_scan and any("jump" in r for r in rep.reasons)


def test_smallest_jumps_found_among_the_worst_jitter():
    for seed in range(3):
        t, T, v, truth = tracker_stream(10 + seed, duration_s=40, jitter_mm=1.0, n_steps=6,
                                        step_range_mm=(5.0, 5.5), n_spikes=3, spike_mm=(5.0, 5.5))
        rep = check_poses(t, T, v, TrackerCheckConfig(), "static")
        missed, false = match([e.t_start for e in rep.jumps], [a for a, _ in truth["steps"] + truth["spikes"]])
        assert not missed and not false, (seed, missed, false)


@pytest.mark.parametrize("motion", ["static", "linear"])
def test_no_false_alarm_on_clean_streams(motion):
    for jitter in (0.1, 0.5, 1.0):
        for seed in range(4):
            t, T, v, _ = tracker_stream(20 + seed, duration_s=60, jitter_mm=jitter, motion=motion, drift_mm=2.0,
                                      drift_tau_s=8.0)
            rep = check_poses(t, T, v, TrackerCheckConfig(), motion, 0.5 if motion == "linear" else None)
            assert rep.jumps == [] and rep.frozen == [], (jitter, seed, rep.jumps)
            if motion == "linear":
                # the line holds the motion within a few sigma of jitter; the stroke is the commanded one
                # (the simulated drift, 2 mm settling plus a slow creep, also leaves the line)
                assert rep.stats["cylinder_radius_p99_mm"] < 3 * jitter + 1.5
                assert abs(rep.stats["length_error_mm"]) < 1.0 + jitter
            if jitter <= 0.5:
                assert rep.fit_for_scan, rep.reasons


def test_static_measures_noise_drift_and_settling():
    t, T, v, _ = tracker_stream(5, duration_s=120, jitter_mm=0.3, drift_mm=3.0, drift_tau_s=10.0)
    rep = check_poses(t, T, v, TrackerCheckConfig(), "static")
    s = rep.stats
    # per-axis noise about the 1 s trend: jitter 0.3 mm 3D RMS is ~0.17 mm per axis
    assert all(0.1 < x < 0.25 for x in s["noise_std_mm"])
    assert 2.5 < s["drift_mm"] < 3.5
    # 3 mm settling exponentially with tau 10 s is within 0.5 mm after ~18 s
    assert 10 < s["settling_time_s"] < 30
    assert rep.fit_for_scan


def test_a_drifting_tracker_is_not_fit():
    t, T, v, _ = tracker_stream(6, duration_s=60, jitter_mm=0.3, drift_mm=6.0, drift_tau_s=60.0)
    rep = check_poses(t, T, v, TrackerCheckConfig(), "static")
    assert not rep.fit_for_scan
    assert any("settled" in r or "drifting" in r for r in rep.reasons)
    # a steady creep of 2 mm/min (settles nowhere) over 3 minutes, at 50 Hz to keep the test small
    t, T, v, _ = tracker_stream(7, duration_s=180, rate_hz=50, jitter_mm=0.3, drift_mm=0.0)
    T[:, :3, 3] += (t - t[0])[:, None] / 60.0 * np.array([2e-3, 0, 0])
    rep = check_poses(t, T, v, TrackerCheckConfig(), "static")
    assert 1.7 < rep.stats["final_drift_rate_mm_per_min"] < 2.4
    assert any("drifting" in r for r in rep.reasons)


def test_linear_scale_error_is_reported():
    t, T, v, _ = tracker_stream(7, duration_s=40, jitter_mm=0.3, motion="linear", stroke_m=0.5)
    rep = check_poses(t, T, v, TrackerCheckConfig(), "linear", nominal_length_m=0.495)
    assert 4.0 < rep.stats["length_error_mm"] < 6.0
    assert any("nominal" in r for r in rep.reasons)


def test_cli_writes_json_plots_and_table(tmp_path, capsys):
    t, T, v, truth = tracker_stream(8, duration_s=30, jitter_mm=0.3, n_steps=2, n_frozen=1)
    v[1000:1050] = False
    f = tmp_path / "poses.csv"
    write_poses_csv(f, PoseStream(t, T, v))
    with open(f, "a") as fh:
        fh.write("12.5,nan,0,0,0,0,0,1,1\n12.6,1,2\n")     # bad rows: warned and skipped
    out = tmp_path / "check"
    rc = main(["tracker-check", str(f), "-o", str(out)])
    assert rc == 1                        # not fit for a scan
    data = json.loads((out / "tracker_check.json").read_text())
    assert data["fit_for_scan"] is False and len(data["jumps"]) == 2 and len(data["frozen"]) == 1
    assert len(data["lost"]) == 1
    for name in ("error_over_time.png", "histograms.png"):
        assert (out / name).stat().st_size > 10_000
    err = capsys.readouterr().err
    assert "NOT fit for a scan" in err and "noise std" in err
    # a clean stream through the CLI: exit 0, and the summary formats
    t, T, v, _ = tracker_stream(9, duration_s=30, jitter_mm=0.2, motion="linear")
    write_poses_csv(f, PoseStream(t, T, v))
    assert main(["tracker-check", str(f), "-o", str(out), "--motion", "linear", "--nominal-length", "0.5",
                 "--no-plots"]) == 0


def test_unusable_input_is_a_clear_error(tmp_path, capsys):
    f = tmp_path / "poses.csv"
    f.write_text("t,tx,ty,tz,qx,qy,qz,qw,valid\n0,0,0,0,0,0,0,1,1\n")
    assert main(["tracker-check", str(f), "-o", str(tmp_path / "o")]) == 2
    assert "only" in capsys.readouterr().err
    assert main(["tracker-check", str(tmp_path / "nope.csv"), "-o", str(tmp_path / "o")]) == 2
