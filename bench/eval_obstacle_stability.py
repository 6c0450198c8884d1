"""Do the boxes of two sessions of the same cell agree? A proxy on one map: the map's points moved
as a second session's map would be (the base stations re-solved: a small rigid change of the
reference frame's registration; other depth noise; other voxels filled), boxes of both, and their
agreement (pipelines.obstacles.agreement: share of boxes with a match within --tol, distances, the
volume either union does not share). The same map twice first: the stage must be deterministic.

    PYTHONPATH=. python bench/eval_obstacle_stability.py OUT/map.ply [--shift-mm 1] [--turn-deg 0.01]
        [--jitter-mm 0.5] [--drop 0.01] [--seeds 1,2,3] [--up 0,0,1] [--fixed-grid] [--set max_boxes=100000]
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np


def perturbed(p: np.ndarray, n: np.ndarray, shift: float, turn_deg: float, jitter: float, drop: float, seed: int):
    """Points p (k, 3) and normals n (k, 3) of a 'second session': turned by turn_deg about a random
    axis through their centre, moved by shift (m) in a random direction, jittered (sigma jitter, m),
    a share `drop` of them left out."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    R = Rotation.from_rotvec(np.radians(turn_deg) * axis / np.linalg.norm(axis)).as_matrix()
    t = rng.normal(size=3)
    t *= shift / np.linalg.norm(t)
    c = p.mean(axis=0)
    keep = rng.random(len(p)) >= drop
    q = (p[keep] - c) @ R.T + c + t + rng.normal(scale=jitter, size=(int(keep.sum()), 3))
    return q, n[keep] @ R.T


def boxes_of(p, n, voxel, up, cfg, T_world_grid=None):
    from pipelines.obstacles import MapInput, find_obstacles

    c = time.process_time()
    res = find_obstacles(MapInput(p, voxel, normals=n, up=up, registration_error=0.002, T_world_grid=T_world_grid), cfg)
    return res.scene.boxes, time.process_time() - c, res.stats, res.T_world_floor


def main() -> None:
    from pipelines.export.ply import load_ply
    from pipelines.obstacles.agreement import best_matches, box_agreement
    from scanmap.config import ObstaclesConfig

    ap = argparse.ArgumentParser()
    ap.add_argument("map")
    ap.add_argument("--up", default="0,0,1")
    ap.add_argument("--shift-mm", type=float, default=1.0)
    ap.add_argument("--turn-deg", type=float, default=0.01)
    ap.add_argument("--jitter-mm", type=float, default=0.5)
    ap.add_argument("--drop", type=float, default=0.01)
    ap.add_argument("--seeds", default="1,2,3")
    ap.add_argument("--tol-mm", type=float, default=3.0)
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="an [obstacles] field for both runs (e.g. max_boxes=100000: the pieces before the budget)")
    ap.add_argument("--worst", type=int, default=5, help="list this many of the first map's least matched boxes")
    ap.add_argument("--fixed-grid", action="store_true", help="the second map cuts its grid in the first's floor frame")
    a = ap.parse_args()
    v, comments = load_ply(a.map)
    p = np.stack([v["x"], v["y"], v["z"]], axis=1).astype(float)
    n = np.stack([v["nx"], v["ny"], v["nz"]], axis=1).astype(float)
    voxel = float(comments.get("voxel_size", 0.015))
    up = np.array([float(x) for x in a.up.split(",")]) if a.up else None
    cfg = ObstaclesConfig()
    for kv in a.set:
        k, val = kv.split("=", 1)
        setattr(cfg, k, type(getattr(cfg, k))(json.loads(val)))
    tol = 1e-3 * a.tol_mm
    base, cpu, st, T_grid = boxes_of(p, n, voxel, up, cfg)
    again = boxes_of(p, n, voxel, up, cfg)[0]
    same = box_agreement(base, again, tol=1e-9)
    out = {"map": a.map, "set": a.set, "fixed_grid": a.fixed_grid, "points": len(p), "boxes": len(base), "cpu_s": round(cpu, 2),
           "box_volume_m3": st["box_volume_m3"], "deterministic": same["matched_share"] == 1.0, "runs": []}
    for seed in [int(s) for s in a.seeds.split(",")]:
        q, m = perturbed(p, n, 1e-3 * a.shift_mm, a.turn_deg, 1e-3 * a.jitter_mm, a.drop, seed)
        other = boxes_of(q, m, voxel, up, cfg, T_grid if a.fixed_grid else None)[0]
        d = best_matches(np.array([b.corners() for b in base]), np.array([b.corners() for b in other]))
        worst = [{"name": base[i].name, "mm": round(1e3 * d[i], 1), "size": base[i].size.round(3).tolist(),
                  "centre": base[i].center.round(2).tolist()} for i in np.argsort(-d)[:a.worst]]
        out["runs"].append({"seed": seed, **{k: (round(x, 4) if isinstance(x, float) else x)
                                             for k, x in box_agreement(base, other, tol=tol).items()},
                            "worst": worst})
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
