"""Obstacles from the fused map: the floor as a plane, everything occupied above it as a few tight,
conservative boxes.

1. Floor (floor.py): RANSAC planes (Open3D); the floor is the lowest large one level with gravity;
   low obstacles inside its clearance (bumps.py: cables) rise out of its local noise.
2. Walls and fences (walls.py): large vertical planes above the floor that fill their face, and whose
   points face along their normal, become thin boxes.
3. Pieces (pieces.py): the rest is clustered on an occupancy grid (26-connected; small clusters are
   noise), cut along the height where its footprint changes (a table's top from its legs), each cut
   re-clustered and cut again at the height that most shrinks the boxes of what falls apart; each
   piece gets a gravity-aligned box with a yaw, or an oriented box where that is much smaller (on
   its faces' frame where its normals are a box's: orient.py, a tipped crate).
4. Cover (cover.py): thin pieces bridged up to what stands on them, stacked pieces merged;
   corners (corners.py): a piece whose four corners the cameras saw free becomes a cross of two boxes;
   footprints (footprint.py): an L or a U with the floor seen in its inside becomes a few boxes.
5. Margin (margin.py): every box is inflated by a margin and boxes that stand on the floor are
   extended down to it.
6. Budget (budget.py): occupied points no box holds (but isolated noise) get boxes, then the
   cheapest merges bring the boxes down to [obstacles] max_boxes; regroup.py refits the merged boxes
   and moves pieces between them (one split, another pair merged) where the exact volumes
   (exact.py) say that frees space.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from scanmap import obstacles as scene_model
from scanmap.config import ObstaclesConfig
from scanmap.errors import ScanmapError
from scanmap.geometry import make_T

from .boxes import Box, yaw_of, yaw_pose
from .bumps import floor_bumps
from .cell import EmptyCropError
from .budget import cover_rest, merge_to_budget, points_in_boxes
from .corners import cut_corners
from .cover import bridge_gaps, merge_stacked
from .floor import basis_from_up, find_floor
from .footprint import LowGrid
from .margin import box_margin, edge_footprints, inflate
from .nearness import NearCells
from .pieces import cluster_boxes, refit_oriented
from .snap import snap_box
from .walls import find_walls, wall_box

__all__ = ["Box", "MapInput", "ObstacleResult", "find_obstacles", "yaw_pose"]


@dataclass
class MapInput:
    """What the obstacle stage reads from the fused map (map frame).

    points (n, 3); voxel: the map's voxel (m); normals (n, 3) give boxes their yaw; frames (n,) how
    many frames saw each point; camera_positions (k, 3) and pixel_angle (rad,
    scanmap.camera.pixel_pitch) widen margins by a pixel's footprint; registration_error (m) widens
    them too; up (3,) is gravity where the tracking frame knows it, up_hint (3,) the cameras' mean up
    (a weak hint, used only without `up`); seen (n,) frames per point, for the box table only;
    keep (n,) bool: the points that may make obstacles (the floor is fitted to all: a workspace crop
    or the robot's carve must not lose it); crop_F (6,) a crop box in the floor frame; T_world_anchor
    (4, 4) a frame fixed in the cell (a reference tracker's): the floor frame's origin and x axis are
    its own projected onto the floor, so two sessions of one cell cut it on the same grid;
    T_world_grid (4, 4): the frame the boxes are made in (z up), where it must not follow this map's
    floor fit: the floor frame of another session of the same cell (ObstacleResult.T_world_floor),
    so both sessions cut their occupancy grids on the same cells (the fitted floor still labels the
    floor's points and sets the clearance; it overrides T_world_anchor)."""
    points: np.ndarray
    voxel: float
    normals: np.ndarray | None = None
    frames: np.ndarray | None = None
    camera_positions: np.ndarray | None = None
    pixel_angle: float = 0.0
    registration_error: float = 0.0
    seen: np.ndarray | None = None
    keep: np.ndarray | None = None
    crop_F: np.ndarray | None = None
    up: np.ndarray | None = None
    up_hint: np.ndarray | None = None
    T_world_anchor: np.ndarray | None = None
    T_world_grid: np.ndarray | None = None


@dataclass
class ObstacleResult:
    scene: scene_model.ObstacleScene
    T_world_floor: np.ndarray          # floor frame: z up along the floor normal
    margin: float
    point_labels: np.ndarray           # (n,) int: -2 floor, -1 noise/below, >= 0 index of the box covering it
    stats: dict = field(default_factory=dict)
    boxes_F: list[Box] = field(default_factory=list)   # the scene's boxes in the floor frame, with members
    occupied: np.ndarray | None = None  # (n,) bool: the occupancy the boxes hold (floor, obstacles; not noise, not cropped)
    box_counts: list = field(default_factory=list)  # per box (map points inside, most frames that saw one), box_counts


def find_obstacles(m: MapInput, cfg: ObstaclesConfig) -> ObstacleResult:
    """Floor plane and conservative boxes from the fused map points."""
    points = np.asarray(m.points, dtype=float)
    if len(points) < 100:
        raise ScanmapError(f"map has only {len(points)} points: too few to find a floor and obstacles")
    T_world_floor, planes, floor_in, clearance = _floor_frame(points, m, cfg)
    if m.T_world_grid is not None:
        T_world_floor = np.asarray(m.T_world_grid, float)
    R_wf, o = T_world_floor[:3, :3], T_world_floor[:3, 3]
    p_F = (points - o) @ R_wf
    n_F = None if m.normals is None else np.asarray(m.normals, dtype=float) @ R_wf
    above = (p_F[:, 2] > clearance) & (p_F[:, 2] < cfg.max_height)
    bump = np.zeros(0, np.int64)
    if planes:
        # a cable inside the clearance is an obstacle, not floor
        bases = np.flatnonzero((p_F[:, 2] > clearance) & (p_F[:, 2] < clearance + 2 * cfg.grid))
        bump = floor_bumps(p_F, np.flatnonzero(floor_in), bases, cfg)
        above[bump] = True
        floor_in = floor_in.copy()
        floor_in[bump] = False
    if m.frames is not None:
        above &= np.asarray(m.frames) >= cfg.min_cluster_frames
    keep = np.ones(len(points), bool) if m.keep is None else np.asarray(m.keep, bool).copy()
    if m.crop_F is not None:
        keep &= np.all((p_F >= m.crop_F[:3]) & (p_F <= m.crop_F[3:]), axis=1)
    if not keep.any():
        raise EmptyCropError(f"the crop box holds none of the {len(points)} map points")
    above &= keep
    idx_above = np.flatnonzero(above)
    boxes, n_walls = _piece_boxes(p_F, n_F, idx_above, cfg, np.isin(idx_above, bump))

    margin = 0.5 * m.voxel + m.registration_error + cfg.margin_extra
    cams_F = None if m.camera_positions is None else (np.asarray(m.camera_positions, float) - o) @ R_wf
    foot = edge_footprints(p_F, cams_F, m.pixel_angle, cfg)

    def grown(bs: list[Box]) -> tuple[list[Box], float]:
        margins = [box_margin(b, margin, foot, n_F, cfg) for b in bs]
        return [inflate(b, mv, clearance, cfg) for b, mv in zip(bs, margins)], max([margin] + [float(v.max()) for v in margins])

    boxes, margin_max = grown(boxes)
    # what the pieces' trims left out and the small clusters get boxes of their own (but isolated
    # noise), then the budget
    extra, noise = cover_rest(p_F, idx_above, boxes, cfg)
    extra, margin_max2 = grown(extra)
    boxes, stats = merge_to_budget(boxes + extra, cfg, _near_cells(p_F, idx_above, noise, cfg))
    if cfg.snap_grid > 0:
        boxes = [snap_box(b, cfg.snap_grid, np.radians(cfg.snap_yaw_deg)) for b in boxes]

    labels = np.full(len(points), -1, int)
    labels[floor_in & keep] = -2
    occupied = floor_in & keep
    occupied[idx_above] = True
    occupied[noise] = False
    for bi, b in enumerate(boxes):
        labels[b.members] = bi
    inside, counts = box_counts(p_F, boxes, m.seen)
    scene = scene_model.ObstacleScene(
        boxes=[scene_model.Box(f"{b.kind}_{bi}", T_world_floor @ b.T, b.size) for bi, b in enumerate(boxes)],
        planes=planes, cylinders=[], spheres=[], frame="map")
    stats.update({
        "boxes": len(boxes), "walls": n_walls, "cover_boxes": len(extra), "noise_points": int(len(noise)),
        "occupied_points": int(len(idx_above)), "noise_share": float(len(noise) / max(1, len(idx_above))),
        "covered_share": float(inside[idx_above].mean()) if len(idx_above) else 1.0,
        "floor_found": bool(planes), "floor_points": int(floor_in.sum()), "floor_bump_points": int(len(bump)), "floor_clearance_m": float(clearance),
        "floor_tilt_deg": float(np.degrees(np.arccos(np.clip(R_wf[2, 2], -1, 1)))),
        "margin_m": margin, "margin_max_m": max(margin_max, margin_max2),
        "box_volume_m3": float(sum(b.volume for b in boxes))})
    stats["box_list"] = box_table(scene, boxes, counts)
    return ObstacleResult(scene, T_world_floor, margin, labels, stats, boxes, occupied, counts)


def _near_cells(p_F: np.ndarray, idx_above: np.ndarray, noise: np.ndarray, cfg: ObstaclesConfig) -> NearCells | None:
    """The space within budget_near_m of the occupied points p_F[idx_above] but noise (nearness.py),
    or None where that is off."""
    occ = np.setdiff1d(idx_above, noise, assume_unique=True)
    if cfg.budget_near_m <= 0 or cfg.budget_near_weight >= 1 or not len(occ):
        return None
    return NearCells(p_F[occ], cfg.grid, cfg.budget_near_m)


def box_counts(p_F: np.ndarray, boxes: list[Box], seen: np.ndarray | None):
    """One pass over the points p_F (n, 3): (n,) bool whether each lies in a box, and per box (map
    points inside, the most frames (seen (n,)) that saw one of them or None)."""
    inside = np.zeros(len(p_F), bool)
    counts = []
    for idx in points_in_boxes(p_F, boxes, 1e-6):
        inside[idx] = True
        counts.append((int(len(idx)), int(seen[idx].max()) if seen is not None and len(idx) else None))
    return inside, counts


def box_table(scene: scene_model.ObstacleScene, boxes: list[Box], counts: list[tuple[int, int | None]]) -> list[dict]:
    """One row per box for report.json: name, kind, size and centre (scene frame, m), yaw about the
    floor's up (deg), volume (m3), map points inside, and frames: the most frames that saw one of
    its points (a lower bound of the frames that saw the box); counts from box_counts."""
    rows = []
    for sb, b, (npts, frames) in zip(scene.boxes, boxes, counts):
        rows.append({"name": sb.name, "kind": b.kind, "size": sb.size.round(4).tolist(),
                     "centre": sb.center.round(4).tolist(), "yaw_deg": round(float(np.degrees(yaw_of(b.T))), 2),
                     "volume_m3": round(sb.volume, 5), "points": npts, "frames": frames})
    return rows


def _floor_frame(points: np.ndarray, m: MapInput, cfg: ObstaclesConfig):
    """(T_world_floor (4, 4), [floor Plane] or [], floor inliers (n,) bool, clearance m)."""
    up = m.up if m.up is not None else (np.array([0.0, 0.0, 1.0]) if m.up_hint is None else m.up_hint)
    up = np.asarray(up, float) / np.linalg.norm(up)
    floor = find_floor(points, m.normals, up, m.up is not None, m.voxel ** 2, cfg)
    if floor is None:
        # no floor: the gravity frame with its origin at the lowest points (a percentile: not a stray)
        T = _anchored(basis_from_up(up), up * np.percentile(points @ up, 0.5), m.T_world_anchor)
        return T, [], np.zeros(len(points), bool), cfg.floor_clearance
    T = _anchored(basis_from_up(floor.normal), -floor.offset * floor.normal, m.T_world_anchor)
    return T, [scene_model.Plane("floor", floor.normal, floor.offset)], floor.inliers, floor.clearance


def _anchored(R_wf: np.ndarray, o_w: np.ndarray, T_world_anchor: np.ndarray | None) -> np.ndarray:
    """The floor frame (4, 4) of rotation R_wf (z up) through the floor point o_w (3,); with an anchor
    (4, 4), turned about z to the anchor's x (its y where x stands nearly upright) and moved along
    the floor under the anchor's origin: fixed in the cell, not in this session's map frame."""
    if T_world_anchor is None:
        return make_T(R_wf, o_w)
    up = R_wf[:, 2]
    A = np.asarray(T_world_anchor, float)
    x = A[:3, 0] if np.linalg.norm(np.cross(A[:3, 0], up)) > 0.5 else A[:3, 1]
    x = x - (x @ up) * up
    x /= np.linalg.norm(x)
    o = A[:3, 3] - ((A[:3, 3] - o_w) @ up) * up
    return make_T(np.column_stack([x, np.cross(up, x), up]), o)


def _piece_boxes(p_F: np.ndarray, n_F: np.ndarray | None, idx_above: np.ndarray, cfg: ObstaclesConfig,
                 low: np.ndarray):
    """Wall boxes and the pieces' boxes (floor frame, not yet grown) of points p_F[idx_above]; (boxes, walls).
    low (m,) bool: the points of idx_above on the floor (bumps.py), which no wall search sees (the
    walls' random draws stay those of the map without them)."""
    tall = idx_above[~low]
    wall_sets = [np.flatnonzero(~low)[w] for w in find_walls(p_F[tall], cfg, n_F=None if n_F is None else n_F[tall])] if cfg.walls and len(tall) else []
    boxes = [wall_box(p_F[idx_above[w]], idx_above[w]) for w in wall_sets]
    taken = np.zeros(len(idx_above), bool)
    for w in wall_sets:
        taken[w] = True
    boxes += cluster_boxes(p_F, n_F, idx_above[~taken], cfg)[0]
    if cfg.bridge_max_gap > 0:
        bridge_gaps(boxes, cfg)
    if cfg.merge_gain >= 0:
        boxes = refit_oriented(merge_stacked(boxes, cfg), boxes, p_F, n_F, cfg)
    low = LowGrid(p_F, cfg.grid) if cfg.footprint_max_parts > 1 else None
    return cut_corners(boxes, p_F, n_F, cfg, low), len(wall_sets)
