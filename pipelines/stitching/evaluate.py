"""Evaluate a stitching result against a simulator's truth (OUT/truth of `scanmap simulate`).

Figures (see issue 4):
- stitched share of the in-group frame pairs the stage tried whose true overlap is >= 30 % (and of all
  such pairs of the groups: the stage tries each frame with a few best partners only);
- share of the frames shown in a group's panorama;
- share of the frames (of those the stage was to use, every frame_step_used-th) in at least one accepted pair;
- wrong pairs: accepted pairs whose reported rotation is off the truth by more than `wrong_deg`
  (a wrong match would be off by degrees; these must not exist); and, as a description of parallax
  rather than of errors, how many accepted homographies transfer frame i's surface points into j
  more than `parallax_px` (median) away from the truth (a homography cannot map a 3-D scene seen
  from two places exactly);
- median inlier reprojection error (median over pairs of the per-pair median), pixels;
- rotation error of the reported R, of the chosen decomposition before refinement, and of the best
  candidate (oracle), against the true relative rotation;
- share of pairs whose chosen candidate is the one nearest the truth (and of the choice made from
  the depth reprojection alone, before the refined motion picks the candidate it agrees with);
- tracker faults: pairs whose tracker relative motion is off the truth by more than the flag limits
  are "affected" (jumps, but also the switching bias after a loss); the share of those flagged, and
  the share of unaffected pairs flagged; and the share flagged of the pairs straddling a simulated
  jump (one frame inside the jump's interval, the other outside).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from scanmap import geometry


def read_truth_camera_poses(truth_dir: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """camera_poses.txt (TUM rows t tx ty tz qx qy qz qw) -> (t (n,), T_world_camera (n,4,4))."""
    rows = np.loadtxt(Path(truth_dir) / "camera_poses.txt", comments="#", ndmin=2)
    return rows[:, 0], geometry.T_from_pose7(rows[:, 1:4], rows[:, 4:8])


def _angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    return float(np.degrees(geometry.rotation_angle(Ra.T @ Rb)))


def _project_into(session, a: int, b: int, T_true: dict, stride: int):
    """Frame a's valid pixels (every `stride`-th) as pixel coordinates uv_a (n,2), where the true poses
    project them in frame b, uv_b (n,2), and whether they land inside b's image, (n,) bool."""
    from scanmap.camera import depth_to_points, project_points

    cam = session.camera
    fr = session.load_frame(a)
    sub = np.zeros_like(fr.valid)
    sub[::stride, ::stride] = True
    p, flat = depth_to_points(fr.depth_m, cam, fr.valid & sub)
    q = geometry.transform_points(np.linalg.inv(T_true[b]) @ T_true[a], p)
    uv_b, _ = project_points(cam, q)
    inside = (q[:, 2] > 0.05) & (uv_b[:, 0] >= 0) & (uv_b[:, 0] < cam.width) & (uv_b[:, 1] >= 0) & (uv_b[:, 1] < cam.height)
    uv_a = np.stack([flat % cam.width, flat // cam.width], 1).astype(float)
    return uv_a, uv_b, inside


def true_overlap(session, i: int, j: int, T_true: dict, stride: int = 4) -> float:
    """min(share of i's valid pixels that project into j, and vice versa) under the true poses."""
    out = []
    for a, b in ((i, j), (j, i)):
        _, _, inside = _project_into(session, a, b, T_true, stride)
        if len(inside) == 0:
            return 0.0
        out.append(float(inside.mean()))
    return min(out)


def h_truth_error(session, pair: dict, T_true: dict, stride: int = 6) -> float:
    """Median |H x - true projection| over frame i's valid pixels that land inside j, pixels."""
    uv_i, uv_true, inside = _project_into(session, pair["i"], pair["j"], T_true, stride)
    if len(inside) == 0:
        return float("nan")
    ph = np.hstack([uv_i, np.ones((len(uv_i), 1))]) @ np.asarray(pair["H"]).T
    uv_h = ph[:, :2] / ph[:, 2:3]
    if not inside.any():
        return float("inf")
    return float(np.median(np.linalg.norm(uv_h[inside] - uv_true[inside], axis=1)))


def _step(stitching: dict) -> int:
    """Every how many-th frame the stage stitched (older results: their config's frame_step)."""
    return max(int(stitching.get("frame_step_used", stitching.get("config", {}).get("frame_step", 1))), 1)


def _wanted(session, stitching: dict) -> set:
    """The frames the stage was to use: frames_used (after [stitch] min_new_view), else every
    frame_step_used-th (older results)."""
    if stitching.get("frames_used") is not None:
        return {int(k) for k in stitching["frames_used"]}
    return {r.index for r in session.frames[::_step(stitching)]}


def frames_in_pairs_share(session, stitching: dict) -> float | None:
    """Share of the frames the stage was to use (every frame_step_used-th) that are in an accepted pair."""
    wanted = _wanted(session, stitching)
    paired = {k for p in stitching["pairs"] for k in (p["i"], p["j"])}
    return None if not wanted else len(wanted & paired) / len(wanted)


def frames_in_panoramas_share(session, stitching: dict) -> float | None:
    """Share of the frames the stage was to use (every frame_step_used-th) shown in a group's panorama."""
    wanted = _wanted(session, stitching)
    shown = {k for g in stitching["groups"] for p in g["panoramas"] for k in p["frames"]}
    return None if not wanted else len(wanted & shown) / len(wanted)


def _true_poses(session, truth_dir) -> dict:
    """{frame index: T_world_camera (4, 4)} of the truth, for frames whose time the truth holds."""
    t_true, T_list = read_truth_camera_poses(truth_dir)
    T_true = {}
    for rec in session.frames:
        k = int(np.argmin(np.abs(t_true - rec.t)))
        if abs(t_true[k] - rec.t) < 1e-3:
            T_true[rec.index] = T_list[k]
    return T_true


def _in_group_coverage(session, stitching: dict, T_true: dict, min_true_overlap: float):
    """(needed, stitched, missed pairs, needed of those tried) among in-group pairs with enough true
    overlap. The stage matches each frame with a few best-overlapping partners only
    ([stitch] pair_neighbours), so the pairs it tried are the ones its matching is judged on."""
    accepted = {(p["i"], p["j"]) for p in stitching["pairs"] if not p.get("cross_group")}
    tried = accepted | {(min(r["i"], r["j"]), max(r["i"], r["j"])) for r in stitching.get("rejected", [])}
    n_need = n_done = n_tried = 0
    missed = []
    for g in stitching["groups"]:
        fr = [k for k in g["frames"] if k in T_true]
        for a in range(len(fr)):
            for b in range(a + 1, len(fr)):
                i, j = sorted((fr[a], fr[b]))
                if true_overlap(session, i, j, T_true) >= min_true_overlap:
                    n_need += 1
                    n_tried += (i, j) in tried
                    if (i, j) in accepted:
                        n_done += 1
                    elif (i, j) in tried:
                        missed.append([i, j])
    return n_need, n_done, missed, n_tried


def _nearest_candidate(p: dict, T_j_i: np.ndarray):
    """(oracle rotation error deg, chosen is nearest, chosen before refinement is nearest or None)."""
    cands = p["candidates"]
    R_t = T_j_i[:3, :3]
    errs = np.array([_angle_deg(np.asarray(c["R"]), R_t) for c in cands])
    # candidates come as (R, t, n) and (R, -t, -n): ties in R are broken by t's direction
    tdir = T_j_i[:3, 3] / max(np.linalg.norm(T_j_i[:3, 3]), 1e-12)
    tang = np.array([np.degrees(np.arccos(np.clip(np.dot(np.asarray(c["t_over_d"]) /
                     max(np.linalg.norm(c["t_over_d"]), 1e-12), tdir), -1, 1))) for c in cands])
    best = min(range(len(cands)), key=lambda k: (round(errs[k], 6), tang[k]))

    def is_best(ch):
        return bool(ch == best or (abs(errs[ch] - errs[best]) < 1e-6 and abs(tang[ch] - tang[best]) < 1e-6))

    before = p.get("chosen_before_refinement", -1)
    return float(errs.min()), is_best(p["chosen"]), (is_best(before) if before >= 0 else None)


def _pair_errors(session, stitching: dict, T_true: dict, frot: float, ftr: float) -> dict:
    """Per accepted pair with a truth: lists of errors against it, and the tracker-check outcome."""
    e = {k: [] for k in ("rot", "rot_dec", "rot_orc", "reproj", "herr", "nearest", "tr_err", "nearest0",
                         "affected", "flagged")}
    for p in stitching["pairs"]:
        i, j = p["i"], p["j"]
        if i not in T_true or j not in T_true:
            continue
        T_j_i = np.linalg.inv(T_true[j]) @ T_true[i]
        e["herr"].append(h_truth_error(session, p, T_true))
        if p.get("reproj_median_px") is not None:
            e["reproj"].append(p["reproj_median_px"])
        if "R" not in p:
            continue
        R_t = T_j_i[:3, :3]
        e["rot"].append(_angle_deg(np.asarray(p["R"]), R_t))
        e["rot_dec"].append(_angle_deg(np.asarray(p["R_decomposition"]), R_t))
        if p.get("t_m") is not None:
            e["tr_err"].append(1000 * float(np.linalg.norm(np.asarray(p["t_m"]) - T_j_i[:3, 3])))
        if p.get("candidates"):
            orc, near, near0 = _nearest_candidate(p, T_j_i)
            e["rot_orc"].append(orc)
            e["nearest"].append(near)
            if near0 is not None:
                e["nearest0"].append(near0)
        if "tracker" in p and "consistency" in p:
            Rk, tk = np.asarray(p["tracker"]["R"]), np.asarray(p["tracker"]["t_m"])
            e_tr = 1000 * float(np.linalg.norm(tk - T_j_i[:3, 3]))
            e["affected"].append(bool(_angle_deg(Rk, R_t) > frot or e_tr > ftr))
            e["flagged"].append(bool(p["consistency"]["flagged"]))
    return e


def _jump_flags(session, stitching: dict, truth_dir) -> list[bool]:
    """Flagged or not, per checked pair straddling a simulated jump (one frame inside its interval)."""
    jumps = []
    fj = Path(truth_dir) / "faults.json"
    if fj.exists():
        jumps = [(e["t_start"], e["t_end"]) for e in json.loads(fj.read_text()).get("events", [])
                 if e.get("type") == "jump"]
    t_of = {r.index: r.t for r in session.frames}
    out = []
    for p in stitching["pairs"]:
        if "consistency" not in p or p["i"] not in t_of or p["j"] not in t_of:
            continue
        inside = [any(a <= t_of[k] <= b for a, b in jumps) for k in (p["i"], p["j"])]
        if inside[0] != inside[1]:
            out.append(bool(p["consistency"]["flagged"]))
    return out


def _med(x) -> float | None:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return None if x.size == 0 else float(np.median(x))


def _share(x) -> float | None:
    return None if len(x) == 0 else float(np.mean(x))


def evaluate(session, stitching: dict, truth_dir: str | Path, *, min_true_overlap: float = 0.3,
             wrong_deg: float = 2.0, parallax_px: float = 10.0, flag_rotation_deg: float | None = None,
             flag_translation_mm: float | None = None) -> dict:
    """All figures for one simulated scan. stitching: the stitching.json content."""
    T_true = _true_poses(session, truth_dir)
    cfg = stitching.get("config", {})
    frot = cfg.get("flag_rotation_deg", 1.0) if flag_rotation_deg is None else flag_rotation_deg
    ftr = cfg.get("flag_translation_mm", 10.0) if flag_translation_mm is None else flag_translation_mm
    n_need, n_done, missed, n_tried = _in_group_coverage(session, stitching, T_true, min_true_overlap)
    e = _pair_errors(session, stitching, T_true, frot, ftr)
    jump_flags = _jump_flags(session, stitching, truth_dir)
    rot = e["rot"]
    aff, flg = np.array(e["affected"], bool), np.array(e["flagged"], bool)
    herr_a = np.asarray(e["herr"], float)
    return {
        "frames_in_pairs_share": frames_in_pairs_share(session, stitching),
        "pairs_true_overlap_ge": min_true_overlap,
        "pairs_needed": n_tried, "pairs_stitched": n_done,
        "stitched_share": None if n_tried == 0 else n_done / n_tried,
        "pairs_overlapping_in_groups": n_need,
        "stitched_share_of_all_overlapping": None if n_need == 0 else n_done / n_need,
        "frames_in_panoramas_share": frames_in_panoramas_share(session, stitching),
        "missed_pairs": missed,
        "accepted_pairs": len(stitching["pairs"]),
        "wrong_pairs": int(np.count_nonzero(np.asarray(rot, float) > wrong_deg)),
        "rotation_err_max_deg": None if not rot else float(np.max(rot)),
        "h_over_parallax_px_pairs": int(np.count_nonzero(~(herr_a <= parallax_px))) if herr_a.size else 0,
        "h_truth_error_median_px": _med(e["herr"]),
        "inlier_reproj_median_px": _med(e["reproj"]),
        "rotation_err_median_deg": _med(rot),
        "rotation_err_p90_deg": None if not rot else float(np.percentile(rot, 90)),
        "rotation_err_decomposition_median_deg": _med(e["rot_dec"]),
        "rotation_err_oracle_candidate_median_deg": _med(e["rot_orc"]),
        "translation_err_median_mm": _med(e["tr_err"]),
        "chosen_is_nearest_share": _share(e["nearest"]),
        "chosen_before_refinement_is_nearest_share": _share(e["nearest0"]),
        "tracker_affected_pairs": int(aff.sum()),
        "affected_flagged_share": None if aff.sum() == 0 else float(flg[aff].mean()),
        "jump_pairs": len(jump_flags),
        "jump_pairs_flagged_share": _share(jump_flags),
        "unaffected_flagged_share": None if (~aff).sum() == 0 else float(flg[~aff].mean()),
        "panoramas": sum(len(g["panoramas"]) for g in stitching["groups"]) + len(stitching["merged"]),
    }
