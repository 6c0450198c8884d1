"""Do the boxes of two sessions of the same cell agree? A proxy on one map: the map's points moved
as a second session's map would be (the base stations re-solved: a small rigid change of the
reference frame's registration; other depth noise; other voxels filled), boxes of both, and their
agreement (pipelines.obstacles.agreement: share of boxes with a match within --tol, distances, the
volume either union does not share). The same map twice first: the stage must be deterministic.

    PYTHONPATH=. python bench/eval_obstacle_stability.py OUT/map.ply [--shift-mm 1] [--turn-deg 0.01]
        [--jitter-mm 0.5] [--drop 0.01] [--seeds 1,2,3] [--up 0,0,1]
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


def boxes_of(p, n, voxel, up, cfg):
    from pipelines.obstacles import MapInput, find_obstacles

    c = time.process_time()
    res = find_obstacles(MapInput(p, voxel, normals=n, up=up, registration_error=0.002), cfg)
    return res.scene.boxes, time.process_time() - c, res.stats


def main() -> None:
    from pipelines.export.ply import load_ply
    from pipelines.obstacles.agreement import box_agreement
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
    a = ap.parse_args()
    v, comments = load_ply(a.map)
    p = np.stack([v["x"], v["y"], v["z"]], axis=1).astype(float)
    n = np.stack([v["nx"], v["ny"], v["nz"]], axis=1).astype(float)
    voxel = float(comments.get("voxel_size", 0.015))
    up = np.array([float(x) for x in a.up.split(",")]) if a.up else None
    cfg = ObstaclesConfig()
    tol = 1e-3 * a.tol_mm
    base, cpu, st = boxes_of(p, n, voxel, up, cfg)
    again, _, _ = boxes_of(p, n, voxel, up, cfg)
    same = box_agreement(base, again, tol=1e-9)
    out = {"map": a.map, "points": len(p), "boxes": len(base), "cpu_s": round(cpu, 2),
           "box_volume_m3": st["box_volume_m3"], "deterministic": same["matched_share"] == 1.0, "runs": []}
    for seed in [int(s) for s in a.seeds.split(",")]:
        q, m = perturbed(p, n, 1e-3 * a.shift_mm, a.turn_deg, 1e-3 * a.jitter_mm, a.drop, seed)
        other, _, _ = boxes_of(q, m, voxel, up, cfg)
        out["runs"].append({"seed": seed, **{k: (round(x, 4) if isinstance(x, float) else x)
                                             for k, x in box_agreement(base, other, tol=tol).items()}})
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
