"""Fusion throughput: scanmap's voxel fusion vs the all-pairs merge it replaces vs Open3D's
voxel_down_sample, on the same 280,000 points (one run; figures as ratios).

The all-pairs merge (the approach the project started from) compares every point with every other
and averages those within the merge radius: O(n^2). On 280,000 points it would take hours, so it is
timed on subsets and extrapolated quadratically (the two subset sizes show the exponent).

    PYTHONPATH=. python bench/bench_fusion.py [--points 280000] [--voxel 0.01]
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np


def all_pairs_merge(p: np.ndarray, radius: float) -> np.ndarray:
    """The replaced algorithm: for every unmerged point, average every point within `radius` of it."""
    n = len(p)
    merged = np.zeros(n, bool)
    out = []
    for i in range(n):
        if merged[i]:
            continue
        d2 = np.sum((p - p[i]) ** 2, axis=1)   # compares point i with every other point
        near = (d2 <= radius * radius) & ~merged
        merged |= near
        out.append(p[near].mean(axis=0))
    return np.array(out)


def _cloud(n: int, rng) -> tuple[np.ndarray, np.ndarray]:
    """n points on a few noisy planes (a floor and two walls), as fused frames see them."""
    k = n // 3
    floor = np.column_stack([rng.uniform(0, 3, k), rng.uniform(0, 3, k), rng.normal(0, 0.003, k)])
    wall1 = np.column_stack([rng.uniform(0, 3, k), rng.normal(0, 0.003, k), rng.uniform(0, 2, k)])
    wall2 = np.column_stack([rng.normal(0, 0.003, n - 2 * k), rng.uniform(0, 3, n - 2 * k), rng.uniform(0, 2, n - 2 * k)])
    p = np.concatenate([floor, wall1, wall2])
    nrm = np.concatenate([np.tile([0, 0, 1.0], (k, 1)), np.tile([0, 1.0, 0], (k, 1)), np.tile([1.0, 0, 0], (n - 2 * k, 1))])
    return p, nrm


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=280_000)
    ap.add_argument("--voxel", type=float, default=0.01)
    ap.add_argument("--subsets", type=int, nargs=2, default=[4000, 8000])
    args = ap.parse_args()
    import open3d as o3d

    from pipelines.fusion import VoxelFusion

    rng = np.random.default_rng(0)
    p, n = _cloud(args.points, rng)
    w = np.ones(len(p))

    t = time.perf_counter()
    f = VoxelFusion(args.voxel)
    for chunk in np.array_split(np.arange(len(p)), 10):   # as 10 frames
        f.integrate(p[chunk], n[chunk], w[chunk])
    fused = f.result()
    t_ours = time.perf_counter() - t

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
    pc.normals = o3d.utility.Vector3dVector(n)
    t = time.perf_counter()
    down = pc.voxel_down_sample(args.voxel)
    t_o3d = time.perf_counter() - t

    times = []
    for m in args.subsets:
        sub = p[rng.choice(len(p), m, replace=False)]
        t = time.perf_counter()
        all_pairs_merge(sub, args.voxel / 2)
        times.append(time.perf_counter() - t)
    exponent = float(np.log(times[1] / times[0]) / np.log(args.subsets[1] / args.subsets[0]))
    t_naive = times[1] * (args.points / args.subsets[1]) ** 2   # quadratic extrapolation
    res = {
        "points": args.points, "voxel_m": args.voxel,
        "scanmap_fusion_s": t_ours, "scanmap_voxels": len(fused),
        "open3d_voxel_down_sample_s": t_o3d, "open3d_voxels": len(down.points),
        "all_pairs_subset_sizes": args.subsets, "all_pairs_subset_s": times,
        "all_pairs_measured_exponent": exponent,
        "all_pairs_extrapolated_s": t_naive,
        "throughput_pts_per_s": {"scanmap": args.points / t_ours, "open3d": args.points / t_o3d,
                                 "all_pairs_extrapolated": args.points / t_naive},
        "ratio_scanmap_vs_all_pairs": t_naive / t_ours,
        "ratio_scanmap_vs_open3d": t_o3d / t_ours,
    }
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
