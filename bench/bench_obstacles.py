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
The machine is shared: each run is also timed against a fixed reference computation (sorting,
a k-d tree, sparse connected components: the obstacle stage's kinds of work) run just before and
after it, and `ref_ratio` = the stage's CPU / the reference's CPU is the figure to compare between
runs and machines; `cpu_s_at_ref` rescales it to the reference's CPU on the idle machine (--ref-idle).
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np


def run(points, normals, voxel, up, cfg):
    import open3d  # noqa: F401  (the stage's oriented boxes use it; reconstruct has it loaded: not timed)

    from pipelines.obstacles import MapInput, find_obstacles

    m = MapInput(points, voxel, normals=normals, up=up, registration_error=0.002)
    c, w = time.process_time(), time.perf_counter()
    res = find_obstacles(m, cfg)
    return time.process_time() - c, time.perf_counter() - w, res.stats


def reference_cpu() -> float:
    """CPU seconds of a fixed computation of the kinds the stage does (a yardstick of the machine's
    current speed: the CPU time of a process grows with the load of the other cores' users too)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(0)
    x = rng.random((300000, 3))
    c = time.process_time()
    for _ in range(3):
        np.sort(x[:, 0])
        cKDTree(x).query(x[:50000], k=4)
        i = rng.integers(0, len(x), 600000)
        connected_components(coo_matrix((np.ones(len(i) - 1), (i[:-1], i[1:])), shape=(len(x), len(x))))
        x @ x[:3].T
    return time.process_time() - c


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
    ap.add_argument("--ref-idle", type=float, default=0.0,
                    help="the reference computation's CPU s on the idle machine (0: not rescaled)")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="an [obstacles] field (JSON value), e.g. ransac_points=5000")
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
    for kv in a.set:
        k, val = kv.split("=", 1)
        setattr(cfg, k, type(getattr(cfg, k))(json.loads(val)))
    rows = []
    for size in sizes:
        idx = nearest(p, min(size, len(p)))
        cells = len(np.unique(np.floor(p[idx] / cfg.grid).astype(np.int64), axis=0))
        ref0 = reference_cpu()
        cpu, wall, st = run(p[idx], n[idx], voxel, up, cfg)
        ref = 0.5 * (ref0 + reference_cpu())
        rows.append({"points": len(idx), "occupied_cells": cells, "cpu_s": round(cpu, 2), "wall_s": round(wall, 2),
                     "ref_cpu_s": round(ref, 3), "ref_ratio": round(cpu / ref, 2),
                     **({"cpu_s_at_ref": round(cpu / ref * a.ref_idle, 2)} if a.ref_idle > 0 else {}),
                     "cpu_us_per_cell": round(1e6 * cpu / cells, 1),
                     **{k: st[k] for k in ("boxes", "boxes_before_budget", "box_volume_m3", "budget_added_m3",
                                           "noise_share", "covered_share", "floor_found", "floor_tilt_deg")}})
    print(json.dumps({"map": a.map, "set": a.set, "map_points": len(v), "tiles": tiles, "runs": rows}, indent=1, default=float))


if __name__ == "__main__":
    main()
