"""Issue 20's evaluation: a static reference tracker against the switching bias.

For each seed: `scanmap simulate --reference` (faults "all": a loss with a switching bias of 3-30 mm /
0.05-1 deg, jumps, holds, drift, random timing), then four variants: registration off / on, each with the
reference used ([reference] enabled) and ignored. Registration off is what `reconstruct` writes as
camera_poses.txt then (the poses stage's priors), computed without building the map; registration on
is the whole `scanmap reconstruct`. Figures per seed and variant:
- after_loss: the camera position error of the frames in the 2 s after each loss (max and median), and
  its max over those frames in no other fault of the camera's tracker (truth "after_loss" segment);
- rmse_mm: the position RMSE over all frames the result kept (scanmap evaluate's pose metrics).

    PYTHONPATH=. nice -n 10 python bench/eval_reference.py --seeds 101 102 103 104 105 --frames 60 \
        --work /tmp/eval-reference [--moves-mm 5]
    PYTHONPATH=. nice -n 10 python bench/eval_reference.py --pair 201 9201 --frames 60 --work /tmp/eval-reference

--pair: two sessions of cell SEED, the second recorded after a base-station re-solve (--resolve-seed):
their obstacle boxes in the reference frame (and, for contrast, in each map frame), matched one to one
(corner distances) and as two unions of boxes (surface distances); the maps' agreement and each
session's camera error in the reference frame. --obstacles-only: the obstacle stage again on the two
existing maps (this checkout's obstacle code), without simulating or reconstructing again.

Sessions are simulated once and reused from --work. Prints one table and writes WORK/results.json.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

VARIANTS = {   # name: (registration enabled, reference enabled)
    "tracker+ref": (False, True), "tracker": (False, False), "full+ref": (True, True), "full": (True, False)}


def _scanmap(args: list[str]) -> float:
    """Run `python -m scanmap ARGS` from this checkout; returns its CPU seconds (user + sys)."""
    root = Path(__file__).resolve().parents[1]
    before = os.times()
    subprocess.run([sys.executable, "-m", "scanmap", *args], check=True, cwd=root,
                   env={**os.environ, "PYTHONPATH": str(root), "OMP_NUM_THREADS": "1"},
                   stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    after = os.times()
    return (after.children_user - before.children_user) + (after.children_system - before.children_system)


def _config(path: Path, registration: bool, reference: bool) -> Path:
    # the simulated camera has no time offset (latency 0): the estimate is skipped to save CPU
    path.write_text(f"[registration]\nenabled = {str(registration).lower()}\n[reference]\nenabled = {str(reference).lower()}\n"
                    "[poses]\ntime_offset = 0.0\n[reconstruct]\nreport = false\nstitching = false\n")
    return path


def tracker_only(session_dir: Path, out: Path, reference: bool) -> float:
    """What `reconstruct` with registration off writes as camera_poses.txt (the poses stage's priors of
    the frames with a pose), without building the map: camera_poses.txt and report.json's reference
    section in `out`. Returns its CPU seconds."""
    from pipelines.poses import prior_poses
    from pipelines.reconstruct import select_frames, write_tum
    from pipelines.reference import apply_reference, smooth_priors
    from scanmap.config import Config
    from scanmap.session import open_session

    t0 = time.process_time()
    cfg = Config()
    cfg.reference.enabled = reference
    view, analysis = apply_reference(select_frames(open_session(session_dir), cfg.reconstruct), cfg)
    priors = smooth_priors(prior_poses(view, cfg.poses), view, analysis, cfg)
    ok = ~priors.flags["invalid"] & ~priors.flags["frozen"]      # as registration.py's tracker-only path
    out.mkdir(parents=True, exist_ok=True)
    write_tum(out / "camera_poses.txt", priors.t[ok], priors.T_world_camera[ok])
    (out / "report.json").write_text(json.dumps({"reference": analysis.to_dict() if analysis else {}}, default=float))
    return time.process_time() - t0


def truth_bias(truth_dir: Path, t: np.ndarray) -> np.ndarray:
    """(n, 4, 4) the true switching bias B in force at the tracker times t (n,) (faults.json's losses)."""
    faults = json.loads((truth_dir / "faults.json").read_text())["events"]
    B = np.tile(np.eye(4), (len(t), 1, 1))
    for e in sorted((e for e in faults if e["type"] == "loss"), key=lambda e: e["t_end"]):
        B[t >= e["t_end"]] = np.asarray(e["T_offset"])
    return B


def after_loss_errors(result: Path, truth_dir: Path, window_s: float = 2.0, unbias: bool = False) -> dict:
    """Camera position errors (mm) of the result's frames in the window after each loss of tracking.
    unbias: the true switching bias taken off the result first (for the camera's tracker alone: what a
    perfect reference would leave, its own jitter, drift and faults)."""
    from devices.simulator.truth import load_truth
    from scanmap.trajectory import read_tum

    truth = load_truth(truth_dir)
    t_est, T_est = read_tum(result / "camera_poses.txt")
    lat = float(truth.meta["settings"].get("latency_ms", 0.0)) / 1000
    out = []
    clean_after = truth.frame_segments()["after_loss"]     # biased frames in no other fault of the camera's
    for e in (e for e in truth.faults if e["type"] == "loss"):
        m_true = (truth.t - lat >= e["t_end"]) & (truth.t - lat < e["t_end"] + window_s)
        t_sel = truth.t[m_true]
        idx = np.searchsorted(t_est, t_sel)
        ok = (idx < len(t_est)) & (np.abs(t_est[np.minimum(idx, len(t_est) - 1)] - t_sel) < 1e-4)
        if not ok.any():
            out.append({"t_end": e["t_end"], "bias_mm": e["magnitude_mm"], "frames": 0})
            continue
        T_sel = T_est[idx[ok]]
        if unbias:
            T_sel = np.linalg.inv(truth_bias(truth_dir, t_sel[ok] - lat)) @ T_sel
        err = 1000 * np.linalg.norm(T_sel[:, :3, 3] - truth.T_world_camera[m_true][ok][:, :3, 3], axis=1)
        clean = clean_after[m_true][ok]
        out.append({"t_end": e["t_end"], "bias_mm": e["magnitude_mm"], "bias_deg": e["magnitude_deg"],
                    "frames": int(ok.sum()), "max_mm": float(err.max()), "median_mm": float(np.median(err)),
                    "clean_frames": int(clean.sum()), "clean_max_mm": float(err[clean].max()) if clean.any() else np.nan})
    return {"losses": out, "max_mm": max((o.get("max_mm", np.nan) for o in out), default=np.nan),
            "clean_max_mm": max((o.get("clean_max_mm", np.nan) for o in out), default=np.nan)}


def reference_correction_errors(result: Path, truth_dir: Path) -> dict | None:
    """What the reference itself gets wrong (mm): its correction of each tracking frame,
    T_map_ref inv(T_k_ref), against the truth's switching bias B_k, applied to the true camera positions
    of the frames the result kept in that frame: |C_k B_k p - p|. The camera tracker's own faults and
    jitter do not count; None when the reference was not used."""
    from devices.simulator.truth import load_truth

    from scanmap.trajectory import read_tum

    ref = json.loads((result / "report.json").read_text()).get("reference") or {}
    if not ref.get("used"):
        return None
    truth = load_truth(truth_dir)
    kept = np.isin(np.round(truth.t, 4), np.round(read_tum(result / "camera_poses.txt")[0], 4))
    T_tw = np.asarray(json.loads((truth_dir / "truth.json").read_text()).get("T_tracking_world") or np.eye(4), float)
    lat = float(truth.meta["settings"].get("latency_ms", 0.0)) / 1000
    t = truth.t - lat
    B = truth_bias(truth_dir, t)
    segs = ref["segments"]
    C = np.stack([np.asarray(ref["T_map_reference"]) @ np.linalg.inv(np.asarray(s["T_tracking_reference"])) for s in segs])
    k = np.searchsorted(np.asarray([s["t_change"] for s in segs[1:]], float), t, side="right")
    p = truth.T_world_camera[:, :3, 3] @ T_tw[:3, :3].T + T_tw[:3, 3]
    q = np.einsum("nij,nj->ni", C[k] @ B, np.c_[p, np.ones(len(p))])[:, :3]
    err = 1000 * np.linalg.norm(q - p, axis=1)[kept]
    after = k[kept] > 0
    return {"max_mm": float(err.max()), "after_change_max_mm": float(err[after].max()) if after.any() else 0.0,
            "after_change_median_mm": float(np.median(err[after])) if after.any() else 0.0}


def evaluate_seed(seed: int, frames: int, work: Path, moves_mm: float, variants=tuple(VARIANTS)) -> dict:
    from devices.simulator.truth import load_truth
    from pipelines.evaluate import evaluate, load_result

    sim = work / (f"sim{seed}" + (f"_moves{moves_mm:g}" if moves_mm else ""))
    cpu = {}
    if not (sim / "truth" / "truth.json").exists():
        args = ["simulate", str(sim), "--seed", str(seed), "--frames", str(frames), "--reference", "--quiet"]
        cpu["simulate"] = _scanmap(args + (["--reference-moves-mm", str(moves_mm)] if moves_mm else []))
    truth = load_truth(sim / "truth")
    row = {"seed": seed, "frames": frames, "cpu_s": cpu, "variants": {}}
    for name in variants:
        reg, ref = VARIANTS[name]
        out = work / f"out{seed}{'_m' if moves_mm else ''}_{name}"
        cfg = _config(work / f"cfg_{name}.toml", reg, ref)
        if not (out / "report.json").exists():
            if reg:
                cpu[name] = _scanmap(["reconstruct", str(sim / "session"), "-o", str(out), "--config", str(cfg), "--quiet"])
            else:
                cpu[name] = tracker_only(sim / "session", out, ref)
        ev = evaluate(load_result(out), truth)
        rep = json.loads((out / "report.json").read_text())
        row["variants"][name] = {"after_loss": after_loss_errors(out, sim / "truth"),
                                 "rmse_mm": ev["poses"].get("position_rmse_mm"),
                                 "reference_correction": reference_correction_errors(out, sim / "truth"),
                                 "after_loss_unbiased": after_loss_errors(out, sim / "truth", unbias=True) if not ref else None,
                                 "after_loss_rmse_mm": ev["poses"].get("by_segment", {}).get("after_loss", {}).get("position_rmse_mm"),
                                 "reference": {k: rep.get("reference", {}).get(k) for k in ("used", "reason", "noise_mm", "frame_changes")}}
    return row


def _corners(box: dict) -> np.ndarray:
    """(8, 3) corners of an obstacles.json box."""
    T, h = np.asarray(box["T_world_box"]), 0.5 * np.asarray(box["size"])
    c = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * h
    return c @ T[:3, :3].T + T[:3, 3]


def _boxes(result: Path, in_map: bool) -> list[dict]:
    boxes = json.loads((result / "obstacles.json").read_text())["boxes"]
    if not in_map:
        return boxes
    T_map_ref = np.asarray(json.loads((result / "report.json").read_text())["reference"]["T_map_reference"])
    return [{**b, "T_world_box": (T_map_ref @ np.asarray(b["T_world_box"])).tolist()} for b in boxes]


def _box_arrays(boxes: list[dict]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(k, 3) centres, (k, 3, 3) rotations, (k, 3) half sizes of obstacles.json boxes."""
    T = np.array([np.asarray(b["T_world_box"], float) for b in boxes]).reshape(-1, 4, 4)
    return T[:, :3, 3], T[:, :3, :3], 0.5 * np.array([b["size"] for b in boxes], float).reshape(-1, 3)


def union_sdf(p: np.ndarray, boxes: list[dict], chunk: int = 20000) -> np.ndarray:
    """(n,) signed distance (m) of points p (n, 3) to the union of the boxes: exact outside it (the
    nearest box), inside the depth in the deepest box holding the point (a lower bound of the true
    depth where boxes overlap)."""
    c, R, h = _box_arrays(boxes)
    out = np.empty(len(p))
    for a in range(0, len(p), chunk):
        q = np.abs(np.einsum("kji,nkj->nki", R, p[a:a + chunk, None, :] - c[None])) - h[None]   # (n, k, 3)
        sd = np.linalg.norm(np.clip(q, 0, None), axis=2) + np.minimum(q.max(axis=2), 0)
        out[a:a + chunk] = sd.min(axis=1)
    return out


def union_surface(boxes: list[dict], step: float = 0.02, normals: bool = False):
    """(n, 3) points on the surface of the union of the boxes: each face sampled every `step` (m),
    less what lies inside another box; normals: also their faces' outward normals (n, 3)."""
    pts, nrm = [], []
    for c, R, h in zip(*_box_arrays(boxes)):
        for ax in range(3):
            u, v = [a for a in range(3) if a != ax]
            gu = np.linspace(-h[u], h[u], max(2, int(np.ceil(2 * h[u] / step)) + 1))
            gv = np.linspace(-h[v], h[v], max(2, int(np.ceil(2 * h[v] / step)) + 1))
            U, V = np.meshgrid(gu, gv, indexing="ij")
            for sign in (-1, 1):
                q = np.zeros((U.size, 3))
                q[:, u], q[:, v], q[:, ax] = U.ravel(), V.ravel(), sign * h[ax]
                pts.append(q @ R.T + c)
                nrm.append(np.tile(sign * R[:, ax], (len(q), 1)))
    p, n = np.vstack(pts), np.vstack(nrm)
    on = union_sdf(p, boxes) > -1e-6
    return (p[on], n[on]) if normals else p[on]


def face_matched(p: np.ndarray, n: np.ndarray, boxes: list[dict], tol: float, max_deg: float = 2.0,
                 chunk: int = 4000) -> np.ndarray:
    """(m,) bool: whether each surface sample p (m, 3) of one box set, on a face of outward normal
    n (m, 3), lies on a face of one of `boxes` that faces the same way (within max_deg), its plane
    within tol (m) and the sample inside the face (grown by tol): the same face in both sets."""
    c, R, h = _box_arrays(boxes)
    out = np.zeros(len(p), bool)
    cos = np.cos(np.radians(max_deg))
    for a in range(0, len(p), chunk):
        q = np.einsum("kji,mkj->mki", R, p[a:a + chunk, None, :] - c[None])          # (m, k, 3) in box frames
        nb = np.einsum("kji,mj->mki", R, n[a:a + chunk])                              # normals in box frames
        for ax in range(3):
            for sign in (-1.0, 1.0):
                facing = sign * nb[:, :, ax] >= cos
                plane = np.abs(q[:, :, ax] - sign * h[None, :, ax]) <= tol
                others = [o for o in range(3) if o != ax]
                within = np.all(np.abs(q[:, :, others]) <= h[None][:, :, others] + tol, axis=2)
                out[a:a + chunk] |= np.any(facing & plane & within, axis=1)
    return out


def _corner_distance(a: dict, b: dict) -> float:
    """Largest distance (m) from a corner of box a to the nearest corner of box b and back (a box's
    symmetries do not count)."""
    d = np.linalg.norm(_corners(a)[:, None] - _corners(b)[None], axis=2)
    return float(max(d.min(axis=1).max(), d.min(axis=0).max()))


def box_agreement(a: Path, b: Path, in_map: bool = False, tol_mm: float = 3.0) -> dict:
    """How far apart two sessions' obstacle boxes are (mm). per box: a one-to-one match (Hungarian, on
    the corner distance) of a's boxes to b's, each pair's corner distance (boxes left over when the
    counts differ are not matched); union: the distance from each point of one union of boxes' surface
    to the other union (both ways, 2 cm samples): what a planner sees; faces matched: the share of those
    samples that lie on a face of the other set facing the same way (2 deg) within tol_mm (the same
    face, not only a surface nearby: the decomposition agrees there). in_map: both moved from the
    reference frame into their own map frames first (the contrast)."""
    from scipy.optimize import linear_sum_assignment

    A, B = _boxes(a, in_map), _boxes(b, in_map)
    if not A or not B:
        return {"boxes": [len(A), len(B)], "max_mm": float("nan")}
    cost = 1000 * np.array([[_corner_distance(x, y) for y in B] for x in A])
    ia, ib = linear_sum_assignment(cost)
    per = cost[ia, ib]
    (sa, na), (sb, nb) = union_surface(A, normals=True), union_surface(B, normals=True)
    d = 1000 * np.abs(np.concatenate([union_sdf(sa, B), union_sdf(sb, A)]))
    faces = np.concatenate([face_matched(sa, na, B, 1e-3 * tol_mm), face_matched(sb, nb, A, 1e-3 * tol_mm)])
    return {"boxes": [len(A), len(B)], "max_mm": float(per.max()), "median_mm": float(np.median(per)),
            f"within_{tol_mm:g}mm": int((per <= tol_mm).sum()), "per_box_mm": per.round(2).tolist(),
            "union_mm": {"median": float(np.median(d)), "p90": float(np.percentile(d, 90)),
                         "p99": float(np.percentile(d, 99)), "max": float(d.max()),
                         f"share_within_{tol_mm:g}mm": float((d <= tol_mm).mean())},
            f"faces_matched_within_{tol_mm:g}mm": float(faces.mean())}


def _T_ref_map(result: Path) -> np.ndarray:
    return np.linalg.inv(np.asarray(json.loads((result / "report.json").read_text())["reference"]["T_map_reference"]))


def map_agreement(a: Path, b: Path) -> dict:
    """Nearest-neighbour distances (mm) from a's map.ply to b's, in the reference frame and, for
    contrast, each in its own map frame."""
    import open3d as o3d
    from scipy.spatial import cKDTree

    pts = [np.asarray(o3d.io.read_point_cloud(str(r / "map.ply")).points) for r in (a, b)]
    out = {}
    for name, Ts in (("reference_frame", [_T_ref_map(a), _T_ref_map(b)]), ("map_frames", [np.eye(4)] * 2)):
        pa, pb = (p @ T[:3, :3].T + T[:3, 3] for p, T in zip(pts, Ts))
        d = 1000 * cKDTree(pb).query(pa)[0]
        out[name] = {"median_mm": float(np.median(d)), "p90_mm": float(np.percentile(d, 90))}
    return out


def camera_error_in_reference(sim: Path, result: Path) -> dict:
    """The result's camera positions in the reference frame against the truth's (mm)."""
    from devices.simulator.truth import load_truth
    from scanmap.trajectory import read_tum

    truth = load_truth(sim / "truth")
    T_world_ref = np.asarray(json.loads((sim / "truth" / "reference.json").read_text())["T_world_reference"])
    t, T = read_tum(result / "camera_poses.txt")
    idx = [int(np.argmin(np.abs(truth.t - ti))) for ti in t]
    est = _T_ref_map(result) @ T
    true = np.linalg.inv(T_world_ref) @ truth.T_world_camera[idx]
    e = 1000 * np.linalg.norm(est[:, :3, 3] - true[:, :3, 3], axis=1)
    return {"median_mm": float(np.median(e)), "max_mm": float(e.max())}


def rerun_obstacles(sim: Path, result: Path, out: Path, cfg_path: Path) -> Path:
    """The obstacle stage and its exports again on `result`'s map.ply and camera_poses.txt (frame
    reference) into `out`, with this checkout's obstacle code: the decomposition's stability measured
    on the same two maps. out/report.json holds the reference section (T_map_reference) of `result`."""
    from pipelines.export.ply import load_ply
    from pipelines.fusion import FusedMap
    from pipelines.reconstruct import export_stage, obstacle_stage, select_frames
    from pipelines.reference import apply_reference
    from scanmap.config import load_config
    from scanmap.session import open_session
    from scanmap.trajectory import read_tum

    cfg = load_config(cfg_path)
    cfg.obstacles.frame = "reference"
    view, _ = apply_reference(select_frames(open_session(sim / "session"), cfg.reconstruct), cfg)
    v, comments = load_ply(result / "map.ply")
    pts = np.column_stack([v["x"], v["y"], v["z"]]).astype(float)
    fused = FusedMap(pts, np.column_stack([v["nx"], v["ny"], v["nz"]]).astype(float), v["weight"].astype(float),
                     v["observations"].astype(np.int64), v["frames_seen"].astype(np.int64), float(comments["voxel_size"]),
                     v["tentative"].astype(bool) if "tentative" in v.dtype.names else None)
    t, T_map_camera = read_tum(result / "camera_poses.txt")
    out.mkdir(parents=True, exist_ok=True)
    export_stage(obstacle_stage(view, fused, T_map_camera, t, cfg), out, cfg, "cell")
    (out / "report.json").write_text((result / "report.json").read_text())
    return out


def evaluate_pair(seed: int, resolve_seed: int, frames: int, work: Path, obstacles_only: bool = False) -> dict:
    """Two sessions of cell `seed`, the second after a base-station re-solve, each through the whole
    `scanmap reconstruct --frame reference`: their boxes in the reference frame, and for contrast in
    each one's map frame (the same boxes moved by the report's T_map_reference)."""
    sims = [work / f"pair{seed}_a", work / f"pair{seed}_r{resolve_seed}"]
    outs = []
    for sim, extra in zip(sims, ([], ["--resolve-seed", str(resolve_seed)])):
        if not (sim / "truth" / "truth.json").exists():
            _scanmap(["simulate", str(sim), "--seed", str(seed), "--frames", str(frames), "--reference", "--quiet", *extra])
        out = work / f"{sim.name}_full_reference"
        if not (out / "report.json").exists():
            _scanmap(["reconstruct", str(sim / "session"), "-o", str(out), "--frame", "reference", "--quiet",
                      "--config", str(_config(work / "cfg_pair.toml", True, True))])
        outs.append(out)
    box_outs = outs
    if obstacles_only:
        box_outs = [rerun_obstacles(sim, out, out.with_name(out.name + "_obstacles"), work / "cfg_pair.toml")
                for sim, out in zip(sims, outs)]
    row = {"seed": seed, "resolve_seed": resolve_seed, "reference_frame": box_agreement(*box_outs),
           "map_frame": box_agreement(*box_outs, in_map=True), "maps": map_agreement(*outs),
           "camera_in_reference_mm": [camera_error_in_reference(sim, out) for sim, out in zip(sims, outs)]}
    row["references"] = [{k: json.loads((o / "report.json").read_text())["reference"][k]
                          for k in ("used", "reason", "frame_changes")} for o in outs]
    return row


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, nargs="+", default=[101, 102, 103, 104, 105])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--moves-mm", type=float, default=0.0, help="push the reference (bad input)")
    ap.add_argument("--work", default="/tmp/eval-reference")
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--pair", type=int, nargs=2, metavar=("SEED", "RESOLVE_SEED"),
                    help="instead: two sessions of one cell, the second after a base-station re-solve")
    ap.add_argument("--obstacles-only", action="store_true",
                    help="with --pair: the obstacle stage again on the two sessions' maps (this checkout's obstacle code)")
    args = ap.parse_args()
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    if args.pair:
        row = evaluate_pair(args.pair[0], args.pair[1], args.frames, work, args.obstacles_only)
        for k, v in row.items():
            print(k, v if not isinstance(v, dict) or "boxes" not in v else {x: v[x] for x in ("boxes", "max_mm", "median_mm")})
        (work / f"pair{args.pair[0]}_{args.pair[1]}.json").write_text(json.dumps(row, indent=1))
        return
    rows = []
    t0 = time.monotonic()
    for s in args.seeds:
        rows.append(evaluate_seed(s, args.frames, work, args.moves_mm, args.variants))
        r = rows[-1]
        cells = []
        for name, v in r["variants"].items():
            cells.append(f"{name}: after-loss max {v['after_loss']['max_mm']:.2f} mm (clean {v['after_loss']['clean_max_mm']:.2f}), rmse {v['rmse_mm'] or float('nan'):.2f} mm"
                         f"{' (ref used)' if v['reference']['used'] else ''}"
                         f"{'' if v['reference']['used'] or v['reference']['reason'] is None else ' (ref NOT used: ' + v['reference']['reason'][:90] + ')'}")
        print(f"seed {s}: " + "; ".join(cells), flush=True)
        first = next(iter(r["variants"].values()))
        print(f"   losses: {[(round(o['bias_mm'], 1), round(o.get('bias_deg', 0), 2)) for o in first['after_loss']['losses']]}"
              f"  cpu {r['cpu_s']}", flush=True)
    (work / "results.json").write_text(json.dumps(rows, indent=1, default=float))
    print(f"wall {time.monotonic() - t0:.0f} s; wrote {work / 'results.json'}")


if __name__ == "__main__":
    main()
