"""The reconstruction's composition: the frame subset every stage sees, stage timing, the report dict."""
import json

import numpy as np
import pytest

from scanmap.config import Config
from scanmap.errors import SessionError


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    from devices.simulator.scan import simulate
    from scanmap.config import SimulatorConfig

    out = tmp_path_factory.mktemp("sim")
    simulate(out, SimulatorConfig(seed=3, frames=9, faults="jumps"))
    return out


def test_subset_is_the_same_session_with_fewer_frames(sim):
    from scanmap.session import open_session

    s = open_session(sim / "session")
    view = s.subset(s.frames[1::3])
    assert [f.index for f in view.frames] == [f.index for f in s.frames[1::3]]
    assert view.camera is s.camera and view.poses is s.poses and view.path == s.path
    assert len(s.frames) == 9, "the subset must not change the session it came from"
    assert view.load_frame(view.frames[0].index).index == s.frames[1].index
    with pytest.raises(SessionError, match="no frame 0"):
        view.load_frame(0)
    t, T, ok = view.camera_poses_prior()
    assert len(t) == len(T) == len(ok) == 3 and np.allclose(t, [f.t for f in s.frames[1::3]])


def test_timed_records_a_stage_that_raises():
    from pipelines.reconstruct import timed

    timings = {}
    with pytest.raises(ValueError):
        with timed(timings, "stage"):
            raise ValueError("boom")
    assert timings["stage"] >= 0


def test_every_stage_sees_the_frame_subset(sim, tmp_path, monkeypatch):
    """frame_step / max_frames apply to every stage, stitching included (it used to get the whole session)."""
    import pipelines.stitching.run as stitch_run
    from pipelines.reconstruct import reconstruct
    from scanmap.session import open_session

    seen = {}

    def fake_stitch(session, cfg, out, merge_after=None):
        seen["stitching"] = [f.index for f in session.frames]
        return {"status": "recorded by the test"}

    monkeypatch.setattr(stitch_run, "stitch_stage", fake_stitch)
    from scanmap.session_base import Session

    decoded = []
    decode = Session._decode
    monkeypatch.setattr(Session, "_decode", lambda self, rec: decoded.append(rec.index) or decode(self, rec))
    import pipelines.reconstruct as rec_mod

    clouds_made = []
    make = rec_mod.fusion_cloud
    monkeypatch.setattr(rec_mod, "fusion_cloud", lambda s, fr, c: clouds_made.append(fr.index) or make(s, fr, c))
    cfg = Config()
    cfg.reconstruct.frame_step, cfg.reconstruct.max_frames = 2, 4
    cfg.reconstruct.report, cfg.reconstruct.exports = False, []
    session = open_session(sim / "session")
    res = reconstruct(session, cfg, tmp_path / "out")
    expected = [f.index for f in session.frames[::2][:4]]
    assert seen["stitching"] == expected
    rep = json.loads((tmp_path / "out" / "report.json").read_text())
    assert rep["frames"] == 4 and [d["index"] for d in rep["frames_detail"]] == expected
    assert rep["stitching"] == {"status": "recorded by the test"}
    assert set(rep["timings_s"]) >= {"poses", "clouds", "registration", "stitching", "fusion", "obstacles",
                                     "export", "total"}
    assert res.files["map"] == "map.ply" and (tmp_path / "out" / "map.ply").stat().st_size > 0
    # clouds, fusion and free space each went over the frames: each was read and decoded once, and
    # its cloud made once (the clouds stage's, kept for fusion)
    assert sorted(decoded) == expected and rep["frame_cache"]["hits"] >= len(expected)
    assert sorted(clouds_made) == expected


def test_progress_lines_estimate_the_time_left_per_stage():
    import io

    from scanmap.commands.reconstruct import _Progress

    now = [100.0]
    out = io.StringIO()
    p = _Progress("s", False, stream=out, clock=lambda: now[0])
    p("fusion", 1, 11)              # the stage's first report: no rate yet
    now[0] += 10.0
    p.last = ("fusion", -1e9)       # let the next line through the 5 s throttle
    p("fusion", 6, 11)              # 5 frames in 10 s, 5 to go
    now[0] += 1.0
    p("tsdf", 1, 4)                 # a new stage starts its own estimate
    lines = out.getvalue().splitlines()
    assert lines == ["s: fusion 1/11", "s: fusion 6/11, 10 s left", "s: tsdf 1/4"]
