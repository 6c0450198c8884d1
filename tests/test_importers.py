import json
import shutil

import cv2
import numpy as np
import pytest

from scanmap import geometry
from scanmap.camera import depth_to_points
from scanmap.cli import main
from scanmap.errors import SessionError
from scanmap.session import open_session


def _world_points(session, index):
    f = session.load_frame(index)
    p_camera, _ = depth_to_points(f.depth_m, session.camera, f.valid)
    _, T_world_camera, ok = session.camera_poses_prior()
    assert ok[index]
    return geometry.transform_points(T_world_camera[index], p_camera)


def test_redwood_in_place(shared_data):
    s = open_session(shared_data / "redwood")
    assert s.kind == "redwood" and len(s.frames) == 5
    assert (s.camera.fx, s.camera.cx, s.camera.depth) == (525.0, 319.5, "z")
    f = s.load_frame(0)
    assert 0.3 < np.median(f.depth_m[f.valid]) < 5
    # consecutive real frames with their poses see the same surfaces: most points of frame 1 lie
    # within a few centimetres of frame 0's points
    from scipy.spatial import cKDTree

    p0, p1 = _world_points(s, 0), _world_points(s, 1)
    d, _ = cKDTree(p0[::4]).query(p1[::16])
    assert np.median(d) < 0.02


def _make_tum(shared_data, dst):
    red = open_session(shared_data / "redwood")
    (dst / "depth").mkdir(parents=True)
    lines, gt = [], []
    _, T, _ = red.camera_poses_prior()
    t_pose, q = geometry.pose7_from_T(T)
    for i, rec in enumerate(red.frames):
        ts = 1305031102.0 + rec.t
        depth = red.load_frame(rec).depth_m
        cv2.imwrite(str(dst / "depth" / f"{ts:.6f}.png"), np.round(depth * 5000).astype(np.uint16))
        lines.append(f"{ts:.6f} depth/{ts:.6f}.png")
        gt.append(f"{ts:.6f} " + " ".join(f"{v:.9f}" for v in (*t_pose[i], *q[i])))
    (dst / "depth.txt").write_text("# depth maps\n" + "\n".join(lines) + "\n")
    (dst / "groundtruth.txt").write_text("# timestamp tx ty tz qx qy qz qw\n" + "\n".join(gt) + "\n")
    return red


def test_tum_folder_matches_redwood_source(shared_data, tmp_path):
    red = _make_tum(shared_data, tmp_path / "tum")
    with pytest.raises(SessionError, match="intrinsics"):
        open_session(tmp_path / "tum")
    (tmp_path / "tum" / "camera.json").write_text(json.dumps({"fx": 525.0, "fy": 525.0, "cx": 319.5, "cy": 239.5}))
    tum = open_session(tmp_path / "tum")
    assert tum.kind == "tum" and tum.depth_scale == 1 / 5000 and len(tum.frames) == 5
    assert np.allclose(_world_points(tum, 2), _world_points(red, 2), atol=1e-3)


def test_import_converts_to_a_session(shared_data, tmp_path, capsys):
    assert main(["import", str(shared_data / "redwood"), "-o", str(tmp_path / "s")]) == 0
    s = open_session(tmp_path / "s")
    assert s.kind == "scanmap" and len(s.frames) == 5 and s.camera.depth == "z"
    red = open_session(shared_data / "redwood")
    assert np.array_equal(s.load_frame(3).depth_m, red.load_frame(3).depth_m)
    assert main(["info", str(tmp_path / "s")]) == 0


def test_missing_redwood_frames_warn(shared_data, tmp_path, caplog):
    dst = tmp_path / "red"
    shutil.copytree(shared_data / "redwood", dst)
    for p in dst.rglob("*"):
        p.chmod(0o755 if p.is_dir() else 0o644)
    (dst / "depth" / "00004.png").unlink()
    s = open_session(dst)
    assert len(s.frames) == 4 and "4 depth frames but 5 poses" in caplog.text
