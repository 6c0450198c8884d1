"""Score a reconstruction folder against a simulator truth folder.

A result folder holds ``camera_poses.txt`` (TUM, T_map_camera), ``map.ply`` (points or a mesh; its
vertices are scored) and ``obstacles.json`` (scanmap.obstacles.ObstacleScene.to_dict) or
``obstacles.sdf``. Every part is optional; what is missing is reported as not available.

Figures (all in the map frame = the truth's world frame, no alignment):
- camera poses matched by timestamp: position RMSE / max (mm), rotation mean / max (deg), frames posed;
- map accuracy: distance of map points to the true surfaces (median, p95 mm);
- completeness: share of the observed true surface within 1 and 2 cm of a map point;
- obstacle coverage: share of the observed obstacle surface inside an exported primitive (5 mm tolerance);
- box volume (union, grid-sampled) against the true obstacle volume, and the volume farther than 5 cm
  from any true obstacle.
"""
from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from scanmap import geometry
from scanmap.errors import ScanmapError, warn
from scanmap.obstacles import Box, Cylinder, ObstacleScene, Sphere
from scanmap.safeio import read_json, read_text

POSE_MATCH_TOL_S = 2e-3
COVER_TOL_M = 0.005
EXCESS_DIST_M = 0.05


@dataclass
class ResultData:
    t: np.ndarray | None = None            # (m,)
    T_map_camera: np.ndarray | None = None  # (m,4,4)
    points: np.ndarray | None = None        # (n,3)
    obstacles: ObstacleScene | None = None
    source: str = ""


# ------------------------------------------------------------------------------------------- reading

def _pose_from_sdf(text: str | None) -> np.ndarray:
    if not text or not text.strip():
        return np.eye(4)
    try:
        v = [float(x) for x in text.split()]
    except ValueError:
        v = []
    if len(v) != 6 or not np.all(np.isfinite(v)):
        raise ScanmapError(f"SDF pose {text.strip()!r} must be 6 finite numbers (x y z roll pitch yaw)")
    # SDF: rotation = Rz(yaw) Ry(pitch) Rx(roll), i.e. extrinsic x-y-z
    return geometry.make_T(Rotation.from_euler("xyz", v[3:]).as_matrix(), v[:3])


def load_sdf_obstacles(text: str) -> ObstacleScene:
    """Boxes, cylinders and spheres of the <collision> elements of an SDF world or model, with the
    model, link and collision <pose> composed (poses relative to the parent; `relative_to` ignored)."""
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise ScanmapError(f"obstacles.sdf is not valid XML: {exc}") from None
    scene = ObstacleScene(frame="map")

    def walk(el, T_parent: np.ndarray) -> None:
        for model in el.findall("model"):
            T_m = T_parent @ _pose_from_sdf(model.findtext("pose"))
            walk(model, T_m)                       # nested models
            for link in model.findall("link"):
                T_l = T_m @ _pose_from_sdf(link.findtext("pose"))
                for k, col in enumerate(link.findall("collision")):
                    T_c = T_l @ _pose_from_sdf(col.findtext("pose"))
                    name = f"{model.get('name', 'model')}/{link.get('name', 'link')}/{col.get('name', k)}"
                    geom = col.find("geometry")
                    if geom is None:
                        continue
                    try:
                        if geom.find("box") is not None:
                            size = [float(x) for x in geom.find("box").findtext("size", "").split()]
                            if len(size) != 3:
                                raise ValueError(f"box size {size}")
                            scene.boxes.append(Box(name, T_c, size))
                        elif geom.find("cylinder") is not None:
                            c = geom.find("cylinder")
                            scene.cylinders.append(Cylinder(name, T_c, float(c.findtext("radius")),
                                                            float(c.findtext("length"))))
                        elif geom.find("sphere") is not None:
                            scene.spheres.append(Sphere(name, T_c[:3, 3], float(geom.find("sphere").findtext("radius"))))
                    except (TypeError, ValueError) as exc:
                        raise ScanmapError(f"obstacles.sdf: collision {name}: bad geometry ({exc})") from None

    walk(root, np.eye(4))
    for world in root.findall("world"):
        walk(world, np.eye(4))
    return scene.checked("obstacles.sdf")


def load_result(path: str | Path) -> ResultData:
    """Read what a result folder has; raises ScanmapError if it is not a folder or holds nothing to score."""
    import open3d as o3d

    from scanmap.trajectory import read_tum

    path = Path(path)
    if not path.is_dir():
        raise ScanmapError(f"result folder {path} does not exist")
    res = ResultData(source=str(path))
    if (path / "camera_poses.txt").exists():
        res.t, res.T_map_camera = read_tum(path / "camera_poses.txt")
    if (path / "map.ply").exists():
        pc = o3d.io.read_point_cloud(str(path / "map.ply"))
        pts = np.asarray(pc.points)
        if len(pts) == 0:
            warn(f"{path / 'map.ply'} has no points")
        res.points = pts[np.all(np.isfinite(pts), axis=1)]
    if (path / "obstacles.json").exists():
        res.obstacles = ObstacleScene.from_dict(read_json(path / "obstacles.json", expect=dict))
    elif (path / "obstacles.sdf").exists():
        res.obstacles = load_sdf_obstacles(read_text(path / "obstacles.sdf"))
    if res.t is None and res.points is None and res.obstacles is None:
        raise ScanmapError(f"{path} has none of camera_poses.txt, map.ply, obstacles.json, obstacles.sdf")
    return res


# ------------------------------------------------------------------------------------------- metrics

def pose_metrics(t_est: np.ndarray, T_est: np.ndarray, t_true: np.ndarray, T_true: np.ndarray,
                 segments: dict[str, np.ndarray] | None = None) -> dict:
    """Errors of estimated camera poses against the truth, matched by timestamp (nearest within 2 ms).
    segments: name -> mask over the truth frames; each gets its own frames / RMSE / max in "by_segment"."""
    out = {"frames_total": int(len(t_true)), "frames_posed": 0}
    if len(t_est) == 0:
        return out
    order = np.argsort(t_est)
    t_s, T_s = t_est[order], T_est[order]
    i = np.clip(np.searchsorted(t_s, t_true), 1, max(len(t_s) - 1, 1))
    cand = np.stack([np.clip(i - 1, 0, len(t_s) - 1), np.clip(i, 0, len(t_s) - 1)], 1)
    d = np.abs(t_s[cand] - t_true[:, None])
    j = cand[np.arange(len(t_true)), np.argmin(d, axis=1)]
    ok = np.abs(t_s[j] - t_true) <= POSE_MATCH_TOL_S
    if not ok.any():
        return out
    dp = np.linalg.norm(T_s[j[ok], :3, 3] - T_true[ok, :3, 3], axis=1) * 1000
    R_rel = np.swapaxes(T_true[ok, :3, :3], 1, 2) @ T_s[j[ok], :3, :3]
    da = np.degrees(geometry.rotation_angle(R_rel))
    out.update(frames_posed=int(ok.sum()), position_rmse_mm=float(np.sqrt(np.mean(dp ** 2))),
               position_mean_mm=float(dp.mean()), position_max_mm=float(dp.max()),
               rotation_mean_deg=float(da.mean()), rotation_max_deg=float(da.max()))
    if segments:
        by = {}
        for name, mask in segments.items():
            m = np.asarray(mask, bool)[ok]
            entry = {"frames": int(np.sum(mask)), "frames_posed": int(m.sum())}
            if m.any():
                entry.update(position_rmse_mm=float(np.sqrt(np.mean(dp[m] ** 2))), position_max_mm=float(dp[m].max()),
                             rotation_mean_deg=float(da[m].mean()), rotation_max_deg=float(da[m].max()))
            by[name] = entry
        out["by_segment"] = by
    return out


def map_metrics(points: np.ndarray, truth) -> dict:
    import open3d as o3d

    out: dict = {"map_points": int(len(points))}
    if len(points) == 0:
        return out
    mesh = o3d.t.io.read_triangle_mesh(str(truth.mesh_path))
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(mesh)
    dist = rc.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy().astype(np.float64)
    out.update(accuracy_median_mm=float(np.median(dist) * 1000), accuracy_p95_mm=float(np.percentile(dist, 95) * 1000),
               outlier_share_5cm=float(np.mean(dist > 0.05)))
    tree = cKDTree(points)
    dn, _ = tree.query(truth.samples, k=1, distance_upper_bound=0.02, workers=1)
    out.update(completeness_1cm=float(np.mean(dn <= 0.01)), completeness_2cm=float(np.mean(dn <= 0.02)))
    obst = truth.labels > 0
    if obst.any():
        out["completeness_2cm_obstacles"] = float(np.mean(dn[obst] <= 0.02))
    return out


def _primitives(scene: ObstacleScene) -> list[tuple]:
    prims = [("box", b.T_world_box, b.size) for b in scene.boxes]
    prims += [("cylinder", c.T_world_cyl, np.array([c.radius, c.length])) for c in scene.cylinders]
    prims += [("sphere", geometry.make_T(np.eye(3), s.center), np.array([s.radius])) for s in scene.spheres]
    return prims


def _bounding_radius(kind: str, dims: np.ndarray) -> float:
    if kind == "box":
        return float(np.linalg.norm(dims) / 2)
    if kind == "cylinder":
        return float(np.hypot(dims[0], dims[1] / 2))
    return float(dims[0])


def _local(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    return np.einsum("ij,jk->ik", p - T[:3, 3], T[:3, :3])


def _inside(kind: str, T: np.ndarray, dims: np.ndarray, p: np.ndarray, tol: float) -> np.ndarray:
    q = _local(T, p)
    if kind == "box":
        return np.all(np.abs(q) <= dims / 2 + tol, axis=1)
    if kind == "cylinder":
        return (np.hypot(q[:, 0], q[:, 1]) <= dims[0] + tol) & (np.abs(q[:, 2]) <= dims[1] / 2 + tol)
    return np.linalg.norm(q, axis=1) <= dims[0] + tol


def _true_parts(truth) -> list[tuple]:
    """(kind, T, dims, centre, bounding radius) of every true obstacle part."""
    out = []
    for ob in truth.obstacles:
        for part in ob.parts:
            dims = part.size if part.kind == "box" else np.array([part.radius, part.length])
            out.append((part.kind, part.T_world_part, dims, part.T_world_part[:3, 3], _bounding_radius(part.kind, dims)))
    return out


def _distance_to_solids(p: np.ndarray, parts: list[tuple]) -> np.ndarray:
    """Distance (m) from points (n,3) to the nearest of the given true solids (0 inside)."""
    best = np.full(len(p), np.inf)
    for kind, T, dims, _, _ in parts:
        q = _local(T, p)
        if kind == "box":
            e = np.maximum(np.abs(q) - dims / 2, 0)
        else:
            e = np.maximum(np.c_[np.hypot(q[:, 0], q[:, 1]) - dims[0], np.abs(q[:, 2]) - dims[1] / 2], 0)
        best = np.minimum(best, np.linalg.norm(e, axis=1))
    return best


def _extent(kind: str, dims: np.ndarray) -> np.ndarray:
    return dims if kind == "box" else (np.array([2 * dims[0], 2 * dims[0], dims[1]]) if kind == "cylinder"
                                       else np.full(3, 2 * dims[0]))


def _grid_cells(kind: str, dims: np.ndarray, h: float) -> float:
    return float(np.prod(np.maximum(np.ceil(_extent(kind, dims) / h), 1)))


def _primitive_grid(kind: str, T: np.ndarray, dims: np.ndarray, h: float) -> tuple[np.ndarray, float]:
    """Cell centres (n,3) of a grid of spacing ~h filling the primitive, and the volume of one cell.
    Each axis gets a whole number of cells, so a box's volume is exact even when thinner than h."""
    ext = _extent(kind, dims)
    n = np.maximum(np.ceil(ext / h).astype(int), 1)
    step = ext / n
    axes = [-e / 2 + s / 2 + np.arange(k) * s for e, s, k in zip(ext, step, n)]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    p = g @ T[:3, :3].T + T[:3, 3]
    if kind != "box":
        p = p[_inside(kind, T, dims, p, 0.0)]
    return p, float(np.prod(step))


def obstacle_metrics(scene: ObstacleScene, truth, max_samples: int = 1_000_000) -> dict:
    prims = _primitives(scene)
    true_volume = float(sum(o.volume for o in truth.obstacles))
    out: dict = {"primitives": len(prims), "true_obstacle_volume_m3": true_volume,
                 "true_obstacle_volume_no_walls_m3": float(sum(o.volume for o in truth.obstacles if o.kind != "wall"))}
    obst = truth.labels > 0
    walls = np.isin(truth.labels, [k for k, v in truth.obstacle_kinds.items() if v == "wall"])
    pts = truth.samples[obst]
    covered = np.zeros(len(pts), bool)
    for kind, T, dims in prims:
        todo = ~covered
        covered[todo] = _inside(kind, T, dims, pts[todo], COVER_TOL_M)
    out["obstacle_coverage"] = float(covered.mean()) if len(pts) else float("nan")
    inner = ~walls[obst]
    if inner.any():
        out["obstacle_coverage_no_walls"] = float(covered[inner].mean())
    # union volume and excess volume by sampling each primitive on a grid and dropping samples that an
    # earlier primitive already holds
    vol_est = sum(float(np.prod(d)) if k == "box" else (math.pi * d[0] ** 2 * d[1] if k == "cylinder"
                                                         else 4 / 3 * math.pi * d[0] ** 3) for k, _, d in prims)
    h = max(0.015, (vol_est / max_samples) ** (1 / 3)) if vol_est > 0 else 0.015   # ~1.5-2 cm normally
    # every axis gets at least one cell, so thin primitives (a 1 km sheet 1 um thick) take far more
    # cells than their volume says: widen the grid until the count is within the bound
    while sum(_grid_cells(k, d, h) for k, _, d in prims) > 4 * max_samples:
        h *= 1.5
    vol = excess = 0.0
    parts = _true_parts(truth)
    spheres = [(T[:3, 3], _bounding_radius(k, d)) for k, T, d in prims]
    for i, (kind, T, dims) in enumerate(prims):
        g, cell = _primitive_grid(kind, T, dims, h)
        c, r = spheres[i]
        # only primitives and true parts whose bounding spheres come near this one can matter
        for (kind2, T2, dims2), (c2, r2) in zip(prims[:i], spheres[:i]):
            if len(g) and np.linalg.norm(c2 - c) <= r + r2:
                g = g[~_inside(kind2, T2, dims2, g, 0.0)]
        vol += len(g) * cell
        near = [pt for pt in parts if np.linalg.norm(pt[3] - c) <= r + pt[4] + EXCESS_DIST_M]
        if len(g):
            far = _distance_to_solids(g, near) > EXCESS_DIST_M if near else np.ones(len(g), bool)
            excess += float(np.sum(far)) * cell
    out.update(box_volume_m3=vol, excess_volume_m3=excess, volume_grid_m=float(h))
    return out


def step_kind_segments(truth) -> dict[str, np.ndarray]:
    """Masks over the truth frames exposed while an unreturned step of each kind is in force: "frame" (a
    rigid change of tracking frame) and "device" (an offset about the moving tracker; faults.json files
    older than the kinds have only these). They overlap other segments, so they are scored apart."""
    faults = getattr(truth, "faults", None)
    if not faults:
        return {}
    t = truth.t - float(truth.meta.get("settings", {}).get("latency_ms", 0.0)) / 1000.0
    masks = {k: np.zeros(len(t), bool) for k in ("frame", "device")}
    for e in faults:
        if e["type"] == "step":
            kind = "frame" if e.get("step_kind") == "frame" else "device"
            masks[kind] |= (t >= e["t_start"]) & (t < e["t_end"])
    return {k: m for k, m in masks.items() if m.any()}


def evaluate(result: ResultData, truth) -> dict:
    """All figures the result allows; keys of what it lacks are absent."""
    out: dict = {"source": result.source}
    if result.t is not None:
        segments = truth.frame_segments() if hasattr(truth, "frame_segments") else None
        out["poses"] = pose_metrics(result.t, result.T_map_camera, truth.t, truth.T_world_camera, segments)
        steps = step_kind_segments(truth)
        if steps:
            out["poses"]["by_step_kind"] = pose_metrics(result.t, result.T_map_camera, truth.t, truth.T_world_camera,
                                                        steps).get("by_segment", {})
    if result.points is not None:
        out["map"] = map_metrics(result.points, truth)
    if result.obstacles is not None:
        out["obstacles"] = obstacle_metrics(result.obstacles, truth)
    return out


def evaluate_baseline(truth, cfg=None, save_to: str | Path | None = None) -> dict:
    """Score the tracker-only baseline of the truth's session."""
    from pipelines.baseline import tracker_baseline, write_result
    from scanmap.session import open_session

    session = open_session(truth.session_path)
    base = tracker_baseline(session, cfg)
    if save_to is not None:
        write_result(save_to, base)
    res = ResultData(base.t, base.T_map_camera, base.points, None, "tracker-only baseline")
    return evaluate(res, truth)


# ------------------------------------------------------------------------------------------- table

ROWS = [
    ("poses", "frames_posed", "frames posed", "{:.0f}"),
    ("poses", "position_rmse_mm", "camera position RMSE (mm)", "{:.1f}"),
    ("poses", "position_max_mm", "camera position max (mm)", "{:.1f}"),
    ("poses", "rotation_mean_deg", "camera rotation mean (deg)", "{:.3f}"),
    ("poses", "rotation_max_deg", "camera rotation max (deg)", "{:.3f}"),
    ("poses", "by_segment.clean.position_rmse_mm", "  RMSE, tracker clean (mm)", "{:.1f}"),
    ("poses", "by_segment.jump.position_rmse_mm", "  RMSE, during jumps (mm)", "{:.1f}"),
    ("poses", "by_segment.frozen.position_rmse_mm", "  RMSE, tracker frozen (mm)", "{:.1f}"),
    ("poses", "by_segment.loss.position_rmse_mm", "  RMSE, tracking lost (mm)", "{:.1f}"),
    ("poses", "by_segment.after_loss.position_rmse_mm", "  RMSE, after the loss (mm)", "{:.1f}"),
    ("poses", "by_step_kind.frame.position_rmse_mm", "  RMSE, in a change-of-frame step (mm)", "{:.1f}"),
    ("poses", "by_step_kind.device.position_rmse_mm", "  RMSE, in a device-offset step (mm)", "{:.1f}"),
    ("map", "map_points", "map points", "{:.0f}"),
    ("map", "accuracy_median_mm", "map accuracy median (mm)", "{:.1f}"),
    ("map", "accuracy_p95_mm", "map accuracy p95 (mm)", "{:.1f}"),
    ("map", "outlier_share_5cm", "map points > 5 cm off (%)", "pct"),
    ("map", "completeness_1cm", "completeness within 1 cm (%)", "pct"),
    ("map", "completeness_2cm", "completeness within 2 cm (%)", "pct"),
    ("obstacles", "obstacle_coverage", "obstacle coverage (%)", "pct"),
    ("obstacles", "obstacle_coverage_no_walls", "  without fence walls (%)", "pct"),
    ("obstacles", "box_volume_m3", "box volume (m3)", "{:.3f}"),
    ("obstacles", "true_obstacle_volume_m3", "true obstacle volume (m3)", "{:.3f}"),
    ("obstacles", "true_obstacle_volume_no_walls_m3", "  without fence walls (m3)", "{:.3f}"),
    ("obstacles", "excess_volume_m3", "box volume > 5 cm from obstacles (m3)", "{:.3f}"),
]


def _fmt(d: dict | None, section: str, key: str, fmt: str) -> str:
    v = (d or {}).get(section, {})
    for k in key.split("."):
        v = v.get(k) if isinstance(v, dict) else None
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "-"
    return f"{100 * v:.1f}" if fmt == "pct" else fmt.format(v)


def format_table(columns: dict[str, dict]) -> str:
    """columns: heading -> evaluate() output. Returns a fixed-width table."""
    names = list(columns)
    w0 = max(len(r[2]) for r in ROWS) + 2
    lines = ["metric".ljust(w0) + "".join(n.rjust(14) for n in names)]
    for section, key, label, fmt in ROWS:
        cells = [_fmt(columns[n], section, key, fmt) for n in names]
        if all(c == "-" for c in cells):
            continue
        lines.append(label.ljust(w0) + "".join(c.rjust(14) for c in cells))
    total = next((c.get("poses", {}).get("frames_total") for c in columns.values() if c.get("poses")), None)
    if total is not None:
        lines.append(f"(truth: {total} frames)")
    return "\n".join(lines)
