"""The tracker-only baseline: what a pipeline gets by trusting the tracker.

Camera poses straight from the interpolated tracker stream (``poses.at(frame t) @ T_tracker_camera``,
frames without a trustworthy tracker pose are left out) and a map made of every frame's valid pixels
at those poses, voxel-downsampled. No filtering, no registration: every later stage is scored as an
improvement over this.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from scanmap.config import BaselineConfig


@dataclass
class BaselineResult:
    t: np.ndarray                # (m,) frame times of the posed frames
    T_map_camera: np.ndarray     # (m,4,4)
    frame_index: np.ndarray      # (m,) int
    points: np.ndarray           # (n,3) map points
    frames_total: int


def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """Centroid per voxel. points (n,3) -> (m,3)."""
    if len(points) == 0:
        return points.reshape(0, 3)
    k = np.floor(points / voxel).astype(np.int64) + (1 << 20)
    key = (k[:, 0] << 42) | (k[:, 1] << 21) | k[:, 2]
    _, inv, counts = np.unique(key, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    out = np.zeros((len(counts), 3))
    np.add.at(out, inv, points)
    return out / counts[:, None]


def tracker_baseline(session, cfg: BaselineConfig | None = None) -> BaselineResult:
    """session: a scanmap.session.Session (the pipeline never opens one itself)."""
    from scanmap.camera import depth_to_points
    from scanmap.geometry import transform_points

    cfg = cfg or BaselineConfig()
    t, T, valid = session.camera_poses_prior()
    idx = np.array([f.index for f in session.frames])
    keep = np.flatnonzero(valid)
    by_index = {int(idx[k]): k for k in keep}
    chunks: list[np.ndarray] = []
    acc = 0
    for frame in session.iter_frames([int(idx[k]) for k in keep]):
        k = by_index[frame.index]
        p_camera, _ = depth_to_points(frame.depth_m, session.camera, frame.valid)
        if cfg.max_range > 0:
            p_camera = p_camera[np.linalg.norm(p_camera, axis=1) <= cfg.max_range]
        chunks.append(voxel_downsample(transform_points(T[k], p_camera), cfg.voxel_size))
        acc += len(chunks[-1])
        if acc > 4_000_000:        # keep memory bounded on long recordings
            chunks = [voxel_downsample(np.vstack(chunks), cfg.voxel_size)]
            acc = len(chunks[0])
    points = voxel_downsample(np.vstack(chunks), cfg.voxel_size) if chunks else np.zeros((0, 3))
    return BaselineResult(t[keep], T[keep], idx[keep], points, len(session.frames))


def write_result(out: str | Path, result: BaselineResult) -> Path:
    """Write ``camera_poses.txt`` (TUM, camera to map) and ``map.ply`` into ``out`` (a result folder)."""
    import open3d as o3d

    from scanmap.trajectory import write_tum

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_tum(out / "camera_poses.txt", result.t, result.T_map_camera,
              "tracker-only baseline: T_map_camera per frame, t tx ty tz qx qy qz qw")
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(result.points))
    o3d.io.write_point_cloud(str(out / "map.ply"), pc)
    return out
