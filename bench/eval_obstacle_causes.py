"""Where a simulated cell's excess box volume comes from, by cause (issue 12).

    python bench/eval_obstacle_causes.py [--artefact-m 0.03] [--set field=value] ... CELL_DIR ...

CELL_DIR as for eval_obstacle_cells.py (session/, truth/, res/). The same frames the registration
used are fused again at the simulator's true poses (cached in CELL_DIR/res_true/, the layout of res/),
and the obstacle stage runs on six maps / configurations. Excess = box volume more than 5 cm from
any true solid (pipelines.evaluate). One JSON line per cell with each variant's excess, coverage and
boxes, and the split (sequential differences, so they sum to the total; a negative share is an
interaction):
  budget     reg - reg_nb          the budget's merges (registration's poses)
  misplaced  reg_nb - true_nb      frames off their true pose: ghost and doubled surfaces
  artefacts  true_nb - clean_nb    map points farther than --artefact-m from every true surface
                                   (flying pixels, multipath, fusion's strays) at the true poses
  margin     clean_nb - fit_nb     the margin (half a voxel, pose error, pixel footprint)
  fitting    fit_nb                the boxes of clean, well placed points as fitted (non-box shapes:
                                   pipes, slanted or round objects; walls), split into walls / pieces
nb = no budget (max_boxes 100000); true_bud (true poses with the budget) is printed beside them.
"""
from __future__ import annotations

import argparse
import copy
import json
from pathlib import Path

import numpy as np

from eval_obstacle_cells import config_with, load_map, run_stage


def true_pose_map(cell: Path, cfg):
    """load_map of CELL/res_true: res/'s frames fused at the true camera poses (made once)."""
    from pipelines.reconstruct import _no_progress, fusion_stage, select_frames, write_map, write_tum
    from pipelines.reference import grid_frame
    from scanmap.geometry import T_from_pose7
    from scanmap.session import open_session

    res = cell / "res_true"
    if not (res / "map.ply").exists():
        view = select_frames(open_session(str(cell / "session")), cfg.reconstruct)
        t_view = np.array([f.t for f in view.frames])
        t_used = np.loadtxt(cell / "res" / "camera_poses.txt", comments="#", ndmin=2)[:, 0]
        truth = np.loadtxt(cell / "truth" / "camera_poses.txt", comments="#", ndmin=2)
        i = np.abs(t_view[:, None] - truth[None, :, 0]).argmin(1)
        if np.abs(truth[i, 0] - t_view).max() > 1e-4:
            raise SystemExit(f"{cell}: truth/camera_poses.txt has no pose at some frame times")
        T_true = T_from_pose7(truth[i, 1:4], truth[i, 4:8])
        used = np.abs(t_view[:, None] - t_used[None, :]).min(1) < 1e-4
        fusion = fusion_stage(view, T_true, used, cfg.fusion, cfg.clouds, _no_progress, None, grid_frame(view, cfg.reference))
        res.mkdir(exist_ok=True)
        write_map(fusion.fused, res)
        write_tum(res / "camera_poses.txt", t_view[used], T_true[used])
    return load_map(res)


def _score(stage, truth) -> dict:
    """excess (all, walls' boxes alone, the other boxes alone), coverage, boxes of a stage's result."""
    from pipelines.evaluate import obstacle_metrics

    scene = stage.result.scene
    m = obstacle_metrics(scene, truth)
    out = {"excess": round(m["excess_volume_m3"], 4), "coverage": round(m["obstacle_coverage"], 5),
           "boxes": len(scene.boxes)}
    walls = [b.name.startswith("wall") for b in scene.boxes]
    if any(walls):
        for key, want in (("walls", True), ("pieces", False)):
            sub = copy.copy(scene)
            sub.boxes = [b for b, w in zip(scene.boxes, walls) if w == want]
            out[key] = round(obstacle_metrics(sub, truth)["excess_volume_m3"], 4)
    return out


def causes(cell: Path, cfg, artefact_m: float) -> dict:
    """{variant: score} of the six runs and {cause: m3} of the split (see the module's docstring)."""
    from scipy.spatial import cKDTree

    from devices.simulator.truth import load_truth

    truth = load_truth(str(cell / "truth"))
    nb = copy.deepcopy(cfg)
    nb.obstacles.max_boxes = 100000
    nm = copy.deepcopy(nb)
    nm.obstacles.margin_extra = -(0.5 * cfg.fusion.voxel_size + cfg.registration.expected_pose_error)
    nm.obstacles.edge_pixels = 0.0
    reg, true = load_map(cell / "res"), true_pose_map(cell, cfg)
    dist = cKDTree(truth.samples).query(true[0].points, distance_upper_bound=artefact_m)[0]
    clean = (true[0].subset(np.isfinite(dist)),) + true[1:]
    runs = {"reg": (reg, cfg), "reg_nb": (reg, nb), "true_bud": (true, cfg), "true_nb": (true, nb),
            "clean_nb": (clean, nb), "fit_nb": (clean, nm)}
    score, cpu = {}, 0.0
    for name, (mp, c) in runs.items():
        stage, s = run_stage(cell, *mp, c)
        score[name] = _score(stage, truth)
        cpu += s
    e = {k: v["excess"] for k, v in score.items()}
    split = {"budget": e["reg"] - e["reg_nb"], "misplaced": e["reg_nb"] - e["true_nb"],
             "artefacts": e["true_nb"] - e["clean_nb"], "margin": e["clean_nb"] - e["fit_nb"], "fitting": e["fit_nb"]}
    return {"cell": cell.name, "split_m3": {k: round(v, 4) for k, v in split.items()}, "runs": score,
            "artefact_points": int((~np.isfinite(dist)).sum()), "map_points": len(dist), "stage_cpu_s": round(cpu, 1)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("cells", nargs="+", type=Path)
    ap.add_argument("--artefact-m", type=float, default=0.03, help="map points farther from every true surface are artefacts")
    ap.add_argument("--set", action="append", default=[], help="[obstacles] field=value (JSON value; repeatable)")
    args = ap.parse_args()
    cfg = config_with(args.set)
    for cell in args.cells:
        print(json.dumps(causes(cell, cfg, args.artefact_m)), flush=True)


if __name__ == "__main__":
    main()
