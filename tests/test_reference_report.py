"""report.html's reference tracker panel: the reference's verdict, its noise and motion, the changes
of tracking frame it explained and depth's check of the frames after each (issue 20)."""
import copy

from test_report_html import result  # noqa: F401  (the fixture: a small result folder)

from pipelines.report_html import _template, reference_panel, write_html


def _reference(used=True):
    seg = {"t_start": 0.5, "t_end": 2.0, "samples": 300, "noise_mm": 0.3, "noise_deg": 0.01, "moved_mm": 0.2,
           "move_tol_mm": 1.0, "jitter_mm": 0.3, "drift_mm_per_min": 0.5, "change_mm": 0.0, "change_deg": 0.0,
           "cause": "", "t_change": None}
    later = {**seg, "t_start": 2.4, "t_end": 3.9, "change_mm": 21.5, "change_deg": 0.8, "cause": "camera loss",
             "t_change": 2.4}
    return {"used": used, "reason": "2 tracking frame(s), noise 0.30 mm, moved at most 0.20 mm" if used else
            "the reference moved by 6.0 mm within a tracking frame", "serial": "LHR-REF1", "noise_mm": 0.3,
            "noise_deg": 0.01, "moved_mm": 0.2 if used else 6.0, "jitter_mm": 0.3, "jumps": 1, "steps": 0,
            "losses": 1, "frame_changes": 1, "segments": [seg, later], "events": [], "T_map_reference": None}


def _frames():
    # 20 frames at 5 Hz; frame 14 is in a jump of the camera tracker's own (corrected for that)
    return [{"index": i, "t": 0.2 * i, "flags": (["after_loss"] if i >= 12 else []) + (["jump"] if i == 14 else []),
             "used": True, "correction_mm": 40.0 if i == 14 else 0.1 * i} for i in range(20)]


def test_panel_counts_the_frames_after_each_change_but_the_camera_trackers_own_faults():
    report = {"reference": _reference(), "frames_detail": _frames()}
    panel = reference_panel(report, None)
    first, later = panel["segments"]
    assert first["frames_after"] == "-" and first["corr_max_mm"] is None
    # frames at 2.4 .. 4.2 s (12..19), but frame 14 (its own jump): 7 frames, corrections 1.2 .. 1.9 mm
    assert later["frames_after"] == 7
    assert abs(later["corr_max_mm"] - 1.9) < 1e-9 and abs(later["corr_median_mm"] - 1.6) < 1e-9
    assert abs(later["t_start"] - 2.4) < 1e-9           # times from the first frame (t = 0 here)
    assert panel["after_loss"] == []                   # no truth scored
    html = _template().environment.get_template("report_reference.html.j2").render(reference=panel)
    assert "<b>used</b> (serial LHR-REF1)" in html and "camera loss" in html and "21.5" in html
    assert "frames fitted" not in html                  # a report without camera_smoothing (s5's)
    report["reference"]["camera_smoothing"] = {"window_s": 0.2, "frames_fitted": 17, "frames": 20, "median_shift_mm": 0.42}
    html = _template().environment.get_template("report_reference.html.j2").render(reference=reference_panel(report, None))
    assert "17 of 20, 0.42 mm" in html


def test_panel_shows_the_evaluations_after_loss_errors_and_an_unused_reference():
    report = {"reference": _reference(used=False), "frames_detail": _frames()}
    evaluation = {"result": {"poses": {"by_segment": {"after_loss": {"position_rmse_mm": 1.234, "position_max_mm": 2.5}}}}}
    panel = reference_panel(report, evaluation)
    assert panel["after_loss"] == [("camera position error after the first loss, RMSE (truth)", "1.23 mm"),
                                   ("camera position error after the first loss, max (truth)", "2.50 mm")]
    html = _template().environment.get_template("report_reference.html.j2").render(reference=panel)
    assert "<b>not used</b>" in html and "moved by 6.0 mm" in html and "2.50 mm" in html
    assert reference_panel({"frames_detail": _frames()}, evaluation) is None


def test_the_page_has_the_panel(result):  # noqa: F811
    out, report = result                # (without a reference section the panel is None: not rendered)
    with_ref = copy.deepcopy(report)
    with_ref["reference"] = _reference()
    write_html(out, with_ref)
    html = (out / "report.html").read_text()
    assert html.count("<h2>Reference tracker</h2>") == 1 and "LHR-REF1" in html
