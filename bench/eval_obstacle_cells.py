"""The obstacle stage again on simulated cells' written maps, scored against their truth (no files).

    python bench/eval_obstacle_cells.py [--top N] [--set field=value] ... CELL_DIR ...

CELL_DIR holds session/, truth/ and res/ (map.ply, camera_poses.txt) as `scanmap simulate D` and
`scanmap reconstruct D/session -o D/res` write them. One JSON line per cell: coverage (all, without
fence walls), excess volume (> 5 cm from any true solid, the evaluator's), boxes (before the budget),
noise share, the budget's added union, the stage's CPU. --top N: the N boxes holding the most excess
(with the true obstacles they lie near) and the obstacles with the most uncovered truth samples.
--set changes [obstacles] fields (a before/after on the same maps: footprint_max_parts=0 is the
cover without footprint cuts).
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def load_map(res: Path):
    """(FusedMap, T_map_camera (k, 4, 4), t (k,)) of a reconstruction directory (map.ply, camera_poses.txt)."""
    from pipelines.export.ply import load_ply
    from pipelines.fusion import FusedMap
    from scanmap.geometry import T_from_pose7

    v, com = load_ply(res / "map.ply")
    fused = FusedMap(np.stack([v["x"], v["y"], v["z"]], 1).astype(float), np.stack([v["nx"], v["ny"], v["nz"]], 1).astype(float),
                     v["weight"].astype(float), v["observations"].astype(int), v["frames_seen"].astype(int),
                     float(com["voxel_size"]), v["tentative"].astype(bool) if "tentative" in v.dtype.names else None)
    cams = np.loadtxt(res / "camera_poses.txt", comments="#", ndmin=2)
    return fused, T_from_pose7(cams[:, 1:4], cams[:, 4:8]), cams[:, 0]


def run_stage(cell: Path, fused, T_map_camera: np.ndarray, t: np.ndarray, cfg):
    """(ObstacleStage, CPU s) of the obstacle stage on a map of the cell's session."""
    from pipelines.reconstruct import obstacle_stage
    from scanmap.session import open_session

    t0 = time.process_time()
    stage = obstacle_stage(open_session(str(cell / "session")), fused, T_map_camera, t, cfg)
    return stage, time.process_time() - t0


def config_with(sets: list[str]):
    """The default Config with [obstacles] fields set from "field=value" strings (JSON values)."""
    from scanmap.config import load_config

    cfg = load_config(None)
    for kv in sets:
        k, v = kv.split("=", 1)
        setattr(cfg.obstacles, k, type(getattr(cfg.obstacles, k))(json.loads(v)))
    return cfg


def _stage(cell: Path, cfg):
    return run_stage(cell, *load_map(cell / "res"), cfg)


def _worst(scene, truth, top: int) -> None:
    """Print the boxes with the most excess and the obstacles with the most uncovered samples."""
    from pipelines.evaluate import COVER_TOL_M, EXCESS_DIST_M, _distance_to_solids, _inside, _primitive_grid, _primitives, _true_parts

    parts = _true_parts(truth)
    owners = [ob.name for ob in truth.obstacles for _ in ob.parts]
    rows = []
    for i, (kind, T, dims) in enumerate(_primitives(scene)):
        g, cell = _primitive_grid(kind, T, dims, 0.02)
        if not len(g):
            continue
        dist = np.stack([_distance_to_solids(g, [pt]) for pt in parts], 1)
        far = dist.min(1) > EXCESS_DIST_M
        near = np.bincount(np.argmin(np.where(np.isfinite(dist), dist, 9), axis=1)[~far], minlength=len(parts))
        rows.append((far.sum() * cell, len(g) * cell, scene.boxes[i].name, np.round(dims, 2).tolist(),
                     np.round(T[:3, 3], 2).tolist(), sorted({owners[j] for j in np.argsort(-near)[:3] if near[j]})))
    for r in sorted(rows, key=lambda r: -r[0])[:top]:
        print(f"  excess {r[0]:.3f} of {r[1]:.3f} m3  {r[2]} size {r[3]} at {r[4]} near {r[5]}")
    obst = truth.labels > 0
    pts, lab = truth.samples[obst], truth.labels[obst]
    cov = np.zeros(len(pts), bool)
    for kind, T, dims in _primitives(scene):
        cov[~cov] = _inside(kind, T, dims, pts[~cov], COVER_TOL_M)
    names = {o.id: o.name for o in truth.obstacles}
    unc = sorted(((int((~cov & (lab == k)).sum()), int((lab == k).sum()), names[k]) for k in np.unique(lab)), reverse=True)
    print("  uncovered (obstacle, samples, of):", [(n, u, t) for u, t, n in unc[:top] if u])


def main() -> None:
    from devices.simulator.truth import load_truth
    from pipelines.evaluate import obstacle_metrics
    ap = argparse.ArgumentParser()
    ap.add_argument("cells", nargs="+", type=Path)
    ap.add_argument("--top", type=int, default=0)
    ap.add_argument("--set", action="append", default=[], help="[obstacles] field=value (JSON value; repeatable)")
    args = ap.parse_args()
    cfg = config_with(args.set)
    for cell in args.cells:
        stage, cpu = _stage(cell, cfg)
        st, truth = stage.result.stats, load_truth(str(cell / "truth"))
        m = obstacle_metrics(stage.result.scene, truth)
        print(json.dumps({"cell": cell.name, "cpu_s": round(cpu, 2), "boxes": st["boxes"], "before": st["boxes_before_budget"],
                          "coverage": round(m["obstacle_coverage"], 5), "coverage_no_walls": round(m.get("obstacle_coverage_no_walls", 1.0), 5),
                          "box_m3": round(m["box_volume_m3"], 3), "excess_m3": round(m["excess_volume_m3"], 4),
                          "noise": round(st["noise_share"], 5), "budget_added_m3": round(st["budget_added_m3"], 4)}), flush=True)
        if args.top:
            _worst(stage.result.scene, truth, args.top)


if __name__ == "__main__":
    main()
