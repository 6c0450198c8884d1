"""run_stitching / write_outputs / report_items and `scanmap stitch` on small rendered sessions."""
import json
import shutil

import numpy as np
import pytest

from scanmap.cli import main
from scanmap.session import open_session
from pipelines.stitching.run import report_items, run_stitching, write_outputs
from pipelines.stitching.synthetic import sweep_poses, write_synthetic_session
from scanmap.config import StitchConfig

SMALL = dict(width=160, height=120, f=140.0)


@pytest.fixture(scope="module")
def jump_session(tmp_path_factory):
    """6 frames of a pan; the tracker jumps 25 mm from frame 4 on."""
    p = tmp_path_factory.mktemp("stitch") / "session"
    write_synthetic_session(p, sweep_poses(6, pan_m=0.4), jump_from=4, jump_m=(0.025, 0.0, 0.0), **SMALL)
    return p


@pytest.fixture(scope="module")
def jump_result(jump_session):
    # every pair (not each frame's best partners only): the checks below are per pair, across the jump
    return run_stitching(open_session(jump_session), StitchConfig(pair_neighbours=0))


def test_each_frame_is_matched_with_its_best_overlapping_frames():
    from pipelines.stitching.run import pairs_to_match

    K = np.array([[140.0, 0, 79.5], [0, 140.0, 59.5], [0, 0, 1]])
    T = sweep_poses(10, pan_m=0.9)            # a pan: overlap falls with the distance along it
    nodes = list(range(10))
    depth = {k: 1.5 for k in nodes}
    pairs = pairs_to_match(nodes, dict(enumerate(T)), depth, K, 160, 120, 2)
    assert {(k, k + 1) for k in range(9)} <= set(pairs)       # neighbours along the pan overlap most
    assert all(j - i <= 2 for i, j in pairs) and len(pairs) < 45
    # without poses for every frame: the nearest in time (one each side; the ends reach two ahead);
    # k = 0 or a small group: every pair
    no_pose = dict(enumerate(T[:5]))
    assert set(pairs_to_match(nodes, no_pose, depth, K, 160, 120, 2)) == \
        {(i, i + 1) for i in range(9)} | {(0, 2), (7, 9)}
    assert len(pairs_to_match(nodes, {}, depth, K, 160, 120, 0)) == 45
    assert len(pairs_to_match(nodes[:3], {}, depth, K, 160, 120, 2)) == 3


def test_all_pairs_stitched_and_motion_matches_truth(jump_result):
    res = jump_result
    assert len(res.groups) == 1 and res.groups[0].frames == list(range(6))
    got = {(p.i, p.j) for p in res.pairs}
    assert got == {(i, j) for i in range(6) for j in range(i + 1, 6)}
    T = sweep_poses(6, pan_m=0.4)
    for p in res.pairs:
        T_j_i = np.linalg.inv(T[p.j]) @ T[p.i]
        ang = np.degrees(np.arccos(np.clip((np.trace(p.motion.R.T @ T_j_i[:3, :3]) - 1) / 2, -1, 1)))
        assert ang < 0.5
        assert np.linalg.norm(p.motion.t_m - T_j_i[:3, 3]) < 0.01
        assert np.median(p.hom.reproj_px) < 1.5


def test_tracker_jump_flags_exactly_the_pairs_across_it(jump_result):
    for p in jump_result.pairs:
        across = (p.i < 4) != (p.j < 4)
        assert p.flagged == across, (p.i, p.j, p.translation_mm)
        if across:
            assert 15 < p.translation_mm < 35


def test_outputs_and_report_items(jump_result, tmp_path):
    js = write_outputs(jump_result, tmp_path / "out")
    d = json.loads(js.read_text())
    assert d["groups"][0]["frames"] == list(range(6))
    pair = d["pairs"][0]
    for key in ("i", "j", "H", "inliers", "R", "t_m", "n", "consistency"):
        assert key in pair
    assert np.asarray(pair["H"]).shape == (3, 3) and np.asarray(pair["R"]).shape == (3, 3)
    assert d["consistency"]["flagged"] == 8 and d["consistency"]["pairs"] == 15
    rep = report_items(tmp_path / "out")
    assert rep["panoramas"] and all(p.endswith(".png") for p in rep["panoramas"])
    import cv2
    img = cv2.imread(rep["panoramas"][0], cv2.IMREAD_UNCHANGED)
    assert img is not None and img.ndim == 2 and (img > 0).mean() > 0.5
    assert img.shape[1] > SMALL["width"]           # the pan widened the canvas
    assert len(rep["pairs"]) == 15 and sum(bool(p["flagged"]) for p in rep["pairs"]) == 8


def test_cli_stitch_and_bad_input(jump_session, tmp_path, capsys):
    out = tmp_path / "cli"
    assert main(["stitch", str(jump_session), "-o", str(out), "--json", "--no-merge"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["pairs"] >= 10
    assert (out / "stitching.json").exists() and list((out / "panoramas").glob("group_*.png"))
    assert main(["stitch", str(tmp_path / "nope"), "-o", str(out)]) == 2
    assert main(["stitch", str(jump_session), "-o", str(out), "--method", "ransac", "--binning", "coordinate",
                 "--axis", "x", "--tolerance", "0.5"]) == 0


def test_corrupt_and_missing_amplitude(jump_session, tmp_path, caplog):
    s2 = tmp_path / "s"
    shutil.copytree(jump_session, s2)
    (s2 / "amplitude" / "000002.png").write_bytes(b"not a png")
    res = run_stitching(open_session(s2), StitchConfig())
    frames = {k for p in res.pairs for k in (p.i, p.j)}
    assert 2 not in frames and frames == {0, 1, 3, 4, 5}
    assert any("000002" in r.getMessage() for r in caplog.records)
    # a session without any amplitude is a clear one-line error
    rows = (s2 / "frames.csv").read_text().splitlines()
    hdr = rows[0].split(",")
    k = hdr.index("amplitude")
    fixed = [rows[0]] + [",".join(c if n != k else "" for n, c in enumerate(r.split(","))) for r in rows[1:]]
    (s2 / "frames.csv").write_text("\n".join(fixed) + "\n")
    assert main(["stitch", str(s2), "-o", str(tmp_path / "o2")]) == 2


def test_groups_merge_only_once_the_host_lets_them(jump_session, monkeypatch):
    """merge_after is waited for before the merged panoramas, whose images of all their frames a
    reconstruction holds back until registration is done (the memory peak of a long session)."""
    import pipelines.stitching.run as run
    from scanmap.session import open_session
    order = []
    merge = run._merge_groups
    monkeypatch.setattr(run, "_merge_groups", lambda *a, **k: order.append("merge") or merge(*a, **k))
    res = run.run_stitching(open_session(jump_session), StitchConfig(pair_neighbours=0, max_group_size=3),
                            merge_after=lambda: order.append("allowed"))
    assert order == ["allowed", "merge"] and res.merged
