"""Group frames by camera pose so that each group's frames overlap enough to stitch.

Two rules:
- ``bin_by_coordinate``: the original one. Walk the frames in time order; a frame joins the current
  group while one chosen coordinate (x, y, z of the camera position or the yaw of its viewing
  direction) stays within a tolerance of the group's first frame, else it starts a new group. Blind
  to rotation about the other axes and to how far away the scene is.
- ``bin_by_view`` (default): position and viewing direction together, through the overlap they imply.
  The image of each frame is placed on a fronto-parallel plane at that frame's median scene depth and
  projected into the other camera; the fraction that lands inside the image (the smaller of both
  directions) is the predicted overlap. A frame joins the open group whose first frame it overlaps
  most, if that is at least ``min_overlap``, so the frames of a group, revisits included, overlap.
"""
from __future__ import annotations

import numpy as np

_AXES = {"x": 0, "y": 1, "z": 2}


def _grid(width: int, height: int, n: int = 9) -> np.ndarray:
    u = np.linspace(0.5, width - 0.5, n)
    v = np.linspace(0.5, height - 0.5, max(3, int(round(n * height / width))))
    uu, vv = np.meshgrid(u, v)
    return np.stack([uu.ravel(), vv.ravel()], axis=1)


def predicted_overlap(T_world_a: np.ndarray, T_world_b: np.ndarray, K: np.ndarray, width: int, height: int,
                      depth_a: float | np.ndarray, depth_b: float | np.ndarray | None = None,
                      grid: int = 9) -> np.ndarray:
    """Predicted overlap of camera a with cameras b, in [0, 1].

    T_world_a (4,4), or (n,4,4) for n pairs (a_k, b_k); T_world_b (n,4,4) or (4,4); depth_a scene distance
    (m) of a ((n,) with n a), depth_b (n,) of each b
    (default depth_a). grid: sample points across the image's width (the grid's outer points lie half a
    pixel inside the border, so any motion moves some out: at 9, two distinct poses overlap < ~0.8).
    Returns (n,) min(fraction of a seen by b, fraction of b seen by a).
    """
    Tb = np.asarray(T_world_b, float).reshape(-1, 4, 4)
    n = len(Tb)
    db = np.broadcast_to(np.asarray(depth_a if depth_b is None else depth_b, float), (n,))
    g = _grid(width, height, grid)
    ray = np.stack([(g[:, 0] - K[0, 2]) / K[0, 0], (g[:, 1] - K[1, 2]) / K[1, 1], np.ones(len(g))], 1)

    def frac(T_src, d_src, T_dst):
        # (m,4,4) sources at depth d_src (m,), destinations (m,4,4): fraction of src's grid seen by dst
        p_src = ray[None] * d_src[:, None, None]                       # z = d (fronto-parallel plane)
        # stacked matmuls, not einsum's generic loops (5x the time at these (m, 63, 3) sizes)
        p_w = p_src @ np.transpose(T_src[:, :3, :3], (0, 2, 1)) + T_src[:, None, :3, 3]
        p_d = (p_w - T_dst[:, None, :3, 3]) @ T_dst[:, :3, :3]
        z = p_d[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = K[0, 0] * p_d[..., 0] / z + K[0, 2]
            v = K[1, 1] * p_d[..., 1] / z + K[1, 2]
        inside = (z > 1e-3) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
        return inside.mean(axis=1)

    Ta = np.broadcast_to(np.asarray(T_world_a, float), (n, 4, 4))
    da = np.broadcast_to(np.asarray(depth_a, float), (n,))
    return np.minimum(frac(Ta, da, Tb), frac(Tb, db, Ta))


def overlap_matrix(T_world_a: np.ndarray, depth_a: np.ndarray, T_world_b: np.ndarray, depth_b: np.ndarray,
                   K: np.ndarray, width: int, height: int) -> np.ndarray:
    """(na, nb) predicted_overlap of each camera a (T_world_a (na,4,4), scene depths depth_a (na,) m)
    with each camera b (T_world_b (nb,4,4), depth_b (nb,)): all pairs in one call, the same values
    as a call per camera a (whose setup cost more than its arithmetic: 720 calls on TUM's merge)."""
    na, nb = len(T_world_a), len(T_world_b)
    return predicted_overlap(np.repeat(T_world_a, nb, axis=0), np.tile(T_world_b, (na, 1, 1)), K, width, height,
                             np.repeat(np.asarray(depth_a, float), nb),
                             np.tile(np.asarray(depth_b, float), na)).reshape(na, nb)


def bin_by_view(T_world_camera: np.ndarray, valid: np.ndarray, K: np.ndarray, width: int, height: int,
                scene_depth: np.ndarray | float, *, min_overlap: float = 0.5,
                max_baseline_ratio: float = 0.15, max_group_size: int = 12) -> list[list[int]]:
    """Groups (lists of positions into T_world_camera (n,4,4)) by predicted overlap with the group's
    first frame. Frames with valid False are left out. scene_depth: (n,) or one value, metres.

    max_baseline_ratio bounds the distance to the group's first frame relative to the scene depth:
    a homography only maps a 3-D scene well while the parallax is small, so a walking camera's
    frames are split into several groups even where their views still overlap."""
    n = len(T_world_camera)
    depth = np.broadcast_to(np.asarray(scene_depth, float), (n,))
    groups: list[list[int]] = []
    anchors: list[int] = []
    for k in range(n):
        if not valid[k] or not np.isfinite(depth[k]) or depth[k] <= 0:
            continue
        open_ = [g for g in range(len(groups)) if len(groups[g]) < max_group_size]
        if open_:
            a = np.array([anchors[g] for g in open_])
            # one call for all anchors (the overlap is symmetric): groups that never fill stay open
            ov = predicted_overlap(T_world_camera[k], T_world_camera[a], K, width, height, depth[k], depth[a])
            base = np.linalg.norm(T_world_camera[a, :3, 3] - T_world_camera[k, :3, 3], axis=1)
            ov = np.where(base <= max_baseline_ratio * np.minimum(depth[a], depth[k]), ov, 0.0)
            best = int(np.argmax(ov))
            if ov[best] >= min_overlap:
                groups[open_[best]].append(k)
                continue
        groups.append([k])
        anchors.append(k)
    return groups


def frames_adding_view(T_world_camera: np.ndarray, valid: np.ndarray, K: np.ndarray, width: int, height: int,
                       scene_depth: np.ndarray, min_new_view: float, grid: int = 41) -> np.ndarray:
    """Which frames (in time order) add view: (n,) bool, True where at least ``min_new_view`` of the
    view is not in the last such frame's (predicted overlap on the fronto-parallel plane at the scene
    depth, on a fine grid), and where there is no valid pose or depth to tell. A panorama needs the
    view once; a 15 Hz camera's next frame shows ~9 % new view.
    T_world_camera (n,4,4), valid (n,) bool, scene_depth (n,) m."""
    n = len(T_world_camera)
    keep = np.ones(n, bool)
    if min_new_view <= 0:
        return keep
    last = None
    for k in range(n):
        if not valid[k] or not np.isfinite(scene_depth[k]) or scene_depth[k] <= 0:
            continue
        if last is not None:
            ov = predicted_overlap(T_world_camera[last], T_world_camera[k], K, width, height,
                                   scene_depth[last], scene_depth[k], grid=grid)[0]
            if 1.0 - ov < min_new_view:
                keep[k] = False
                continue
        last = k
    return keep


def _coordinate(T_world_camera: np.ndarray, axis: str) -> np.ndarray:
    if axis == "yaw":
        z = T_world_camera[:, :3, 2]
        return np.unwrap(np.arctan2(z[:, 1], z[:, 0]))
    return T_world_camera[:, _AXES[axis], 3]


def bin_by_coordinate(T_world_camera: np.ndarray, valid: np.ndarray, *, axis: str = "x",
                      tolerance: float = 0.1, max_group_size: int = 12) -> list[list[int]]:
    """The original rule: consecutive frames whose coordinate stays within tolerance of the group's
    first frame's. axis: 'x', 'y', 'z' (m) or 'yaw' (rad). Frames with valid False are left out."""
    if axis not in (*_AXES, "yaw"):
        from scanmap.errors import ConfigError
        raise ConfigError(f"bin axis {axis!r} must be one of x, y, z, yaw")
    c = _coordinate(np.asarray(T_world_camera, float), axis)
    groups: list[list[int]] = []
    first = None
    for k in range(len(c)):
        if not valid[k]:
            continue
        if groups and abs(c[k] - c[first]) <= tolerance and len(groups[-1]) < max_group_size:
            groups[-1].append(k)
        else:
            groups.append([k])
            first = k
    return groups


def group_by_time(positions: np.ndarray, groups: list[list[int]], max_group_size: int = 12,
                  step: int = 1) -> list[list[int]]:
    """Put frames without a pose (positions, ascending) into groups by time: each run of consecutive
    positions (step apart: the stage's frame_step) becomes groups of up to max_group_size (consecutive frames of a hand-held camera
    overlap); a run of one frame joins the group of its neighbour in time (the frame before, else
    the one after) if that has room, since alone it could not be stitched. Returns the new groups;
    `groups` (lists of positions) may be extended in place."""
    runs: list[list[int]] = []
    for p in (int(x) for x in positions):
        if runs and p == runs[-1][-1] + step:
            runs[-1].append(p)
        else:
            runs.append([p])
    owner = {p: g for g in groups for p in g}
    out: list[list[int]] = []
    for run in runs:
        if len(run) == 1:
            g = owner.get(run[0] - step) or owner.get(run[0] + step)
            if g is not None and len(g) < max_group_size:
                g.append(run[0])
                g.sort()
                continue
        out.extend(run[k:k + max_group_size] for k in range(0, len(run), max_group_size))
    return out
