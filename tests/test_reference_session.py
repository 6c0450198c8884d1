"""The optional reference tracker stream of a session (poses_reference.csv, issue 20)."""
import json

import numpy as np

from scanmap import geometry
from scanmap.camera import CameraModel
from scanmap.session import REFERENCE_POSES, SessionWriter, open_session

CAM = CameraModel(32, 24, 30.0, 30.0, 15.5, 11.5, depth="radial", depth_scale=0.001)


def _write(path, reference=True, serial="LHR-REF01"):
    with SessionWriter(path, CAM, np.eye(4), "lighthouse") as w:
        t = np.arange(0, 1.0, 1 / 250)
        T = geometry.make_T(np.eye(3)[None].repeat(len(t), 0), np.column_stack([t * 0.3, 0 * t, 1 + 0 * t]))
        w.add_poses(t, T, np.ones(len(t), bool))
        if reference:
            T_ref = np.repeat(geometry.make_T(np.eye(3), [1.0, 2.0, 0.5])[None], len(t), 0)
            w.add_reference_poses(t[:100], T_ref[:100], np.ones(100, bool), serial=serial)
            T_ref[120, 0, 3] = np.nan                   # written as an invalid row
            w.add_reference_poses(t[100:], T_ref[100:], np.ones(len(t) - 100, bool))
        w.add_frame(0.5, np.full((24, 32), 1000, np.uint16))
    return path


def test_reference_round_trip(tmp_path):
    p = _write(tmp_path / "s")
    meta = json.loads((p / "session.json").read_text())
    assert meta["reference"] == {"poses": REFERENCE_POSES, "serial": "LHR-REF01"}
    s = open_session(p)
    ref = s.reference_poses
    assert ref is not None and len(ref) == 250 and int((~ref.valid).sum()) == 1
    assert np.allclose(ref.positions[ref.valid], [1.0, 2.0, 0.5])
    assert (p / REFERENCE_POSES).read_text().splitlines()[0] == (p / "poses.csv").read_text().splitlines()[0]


def test_no_reference_loads(tmp_path):
    s = open_session(_write(tmp_path / "s", reference=False))
    assert s.reference_poses is None and not (tmp_path / "s" / REFERENCE_POSES).exists()


def test_bad_reference_rows_and_files(tmp_path, caplog):
    p = _write(tmp_path / "s")
    with open(p / REFERENCE_POSES, "a") as f:
        f.write("2.0,nan,0,0,0,0,0,1,1\ngarbage\n2.1,1,2")
    s = open_session(p)
    assert len(s.reference_poses) == 250
    assert "NaN" in caplog.text and "truncated" in caplog.text
    (p / REFERENCE_POSES).write_text("not,a,header\n")
    s = open_session(p)
    assert s.reference_poses is None and "reference tracker ignored" in caplog.text
    (p / REFERENCE_POSES).unlink()
    s = open_session(p)
    assert s.reference_poses is None and "is missing" in caplog.text


def test_append_keeps_reference(tmp_path):
    p = _write(tmp_path / "s")
    with SessionWriter(p, CAM, np.eye(4), "lighthouse", append=True) as w:
        w.add_reference_poses(np.array([5.0]), np.eye(4)[None], np.array([True]))
    s = open_session(p)
    assert len(s.reference_poses) == 251
    assert json.loads((p / "session.json").read_text())["reference"]["serial"] == "LHR-REF01"
