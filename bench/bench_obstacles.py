"""Obstacle stage time on a real map: the fused map of a reconstruction (OUT/map.ply, points and
normals), the whole map and a random half of it (one run; the ratio shows how time grows with the
occupied points), and the box budget's figures.

    python -m scanmap reconstruct ../shared/data/tum_fr1_rpy -o /tmp/tum
    PYTHONPATH=. python bench/bench_obstacles.py /tmp/tum/map.ply [--up 0,0,1]

--up is gravity in the map frame (the TUM mocap world and the Lighthouse frame are z-up); CPU
seconds are process time (Open3D's RANSAC threads count in it), wall seconds depend on the load.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np


def run(points, normals, voxel, up, cfg):
    from pipelines.obstacles import MapInput, find_obstacles

    m = MapInput(points, voxel, normals=normals, up=up, registration_error=0.002)
    c, w = time.process_time(), time.perf_counter()
    res = find_obstacles(m, cfg)
    return time.process_time() - c, time.perf_counter() - w, res.stats


def main() -> None:
    import open3d as o3d

    from scanmap.config import ObstaclesConfig

    ap = argparse.ArgumentParser()
    ap.add_argument("map", help="map.ply of a reconstruction (with normals)")
    ap.add_argument("--up", default="0,0,1", help="gravity up in the map frame ('' = unknown)")
    ap.add_argument("--voxel", type=float, default=0.015)
    a = ap.parse_args()
    pc = o3d.io.read_point_cloud(a.map)
    p, n = np.asarray(pc.points), np.asarray(pc.normals) if pc.has_normals() else None
    up = np.array([float(v) for v in a.up.split(",")]) if a.up else None
    cfg = ObstaclesConfig()
    half = np.random.default_rng(0).random(len(p)) < 0.5
    c_full, w_full, st = run(p, n, a.voxel, up, cfg)
    c_half, w_half, _ = run(p[half], None if n is None else n[half], a.voxel, up, cfg)
    keep = ("boxes", "boxes_before_budget", "box_volume_m3", "budget_added_m3", "noise_share", "covered_share",
            "floor_found", "floor_tilt_deg")
    print(json.dumps({"points": len(p), "cpu_s": round(c_full, 2), "wall_s": round(w_full, 2),
                      "cpu_s_half": round(c_half, 2), "time_ratio_full_vs_half": round(c_full / c_half, 2),
                      **{k: st[k] for k in keep}}, indent=1, default=float))


if __name__ == "__main__":
    main()
