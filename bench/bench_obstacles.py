"""Obstacle stage time against map size on a real map: the fused map of a reconstruction (OUT/map.ply,
points and normals), cut to maps of the given sizes (one run each), with the occupied cells (the
obstacle grid's) each holds and the box budget's figures.

    python -m scanmap reconstruct ../shared/data/tum_fr1_rpy -o /tmp/tum
    PYTHONPATH=. python bench/bench_obstacles.py /tmp/tum/map.ply --sizes 100000,500000 [--up 0,0,1]

A map of n points is the n points nearest the map's centre (a contiguous part of the scene: the
occupied cells shrink with it, which a random subset would not do). Sizes beyond the map are made of
copies of it laid side by side (--tiles, default: as many as the largest size needs), a larger cell
of the same kind. --up is gravity in the map frame (the TUM mocap world and the Lighthouse frame are
z-up). CPU seconds are process time (Open3D's threads count in it); wall seconds depend on the load.
The ratio to compare is CPU seconds per occupied cell across the sizes (linear growth: about equal).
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


def tiled(p: np.ndarray, n: np.ndarray, tiles: int) -> tuple[np.ndarray, np.ndarray]:
    """`tiles` copies of the map (p, n (k, 3)) side by side along x, 1 m apart."""
    step = float(np.ptp(p[:, 0])) + 1.0
    return (np.concatenate([p + [i * step, 0.0, 0.0] for i in range(tiles)]), np.tile(n, (tiles, 1)))


def nearest(p: np.ndarray, size: int) -> np.ndarray:
    """Indices of the `size` points nearest (horizontally) the centre of the points' bounding box."""
    c = 0.5 * (p[:, :2].min(axis=0) + p[:, :2].max(axis=0))
    d = np.linalg.norm(p[:, :2] - c, axis=1)
    return np.argsort(d, kind="stable")[:size]


def main() -> None:
    from pipelines.export.ply import load_ply
    from scanmap.config import ObstaclesConfig

    ap = argparse.ArgumentParser()
    ap.add_argument("map", help="map.ply of a reconstruction (with normals)")
    ap.add_argument("--up", default="0,0,1", help="gravity up in the map frame ('' = unknown)")
    ap.add_argument("--sizes", default="100000,500000", help="map sizes in points")
    ap.add_argument("--tiles", type=int, default=0, help="copies of the map side by side (0: as the sizes need)")
    a = ap.parse_args()
    v, comments = load_ply(a.map)
    p = np.stack([v["x"], v["y"], v["z"]], axis=1).astype(float)
    n = np.stack([v["nx"], v["ny"], v["nz"]], axis=1).astype(float)
    voxel = float(comments.get("voxel_size", 0.015))
    sizes = [int(s) for s in a.sizes.split(",")]
    tiles = a.tiles or int(np.ceil(max(sizes) / len(p)))
    p, n = tiled(p, n, tiles)
    up = np.array([float(x) for x in a.up.split(",")]) if a.up else None
    cfg = ObstaclesConfig()
    rows = []
    for size in sizes:
        idx = nearest(p, min(size, len(p)))
        cells = len(np.unique(np.floor(p[idx] / cfg.grid).astype(np.int64), axis=0))
        cpu, wall, st = run(p[idx], n[idx], voxel, up, cfg)
        rows.append({"points": len(idx), "occupied_cells": cells, "cpu_s": round(cpu, 2), "wall_s": round(wall, 2),
                     "cpu_us_per_cell": round(1e6 * cpu / cells, 1),
                     **{k: st[k] for k in ("boxes", "boxes_before_budget", "box_volume_m3", "budget_added_m3",
                                           "noise_share", "covered_share", "floor_found", "floor_tilt_deg")}})
    print(json.dumps({"map": a.map, "map_points": len(v), "tiles": tiles, "runs": rows}, indent=1, default=float))


if __name__ == "__main__":
    main()
