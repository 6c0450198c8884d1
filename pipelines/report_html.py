"""report.html: a page a person reads to decide whether a scan can be handed to a planner.

Rendered from the result folder alone (map.ply, camera_poses.txt, obstacles.json, report.json and,
when a truth was scored, evaluation.json), so it can be rebuilt after the reconstruction, e.g. once
the evaluation exists: a jinja2 template (templates/report.html.j2), matplotlib pictures in the floor
frame (z up from the fitted floor) and an interactive 3D view (three.js, vendored and embedded so the
page works offline) of the decimated map, the boxes and the camera path.
"""
from __future__ import annotations

import datetime
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from scanmap.config import ReportConfig
from scanmap.errors import ScanmapError, warn

# frame flags that mark a segment, not a fault of the frame (every frame after a first loss carries it)
NOT_FAULTS = {"after_loss"}


@dataclass
class ResultView:
    """What the pictures draw, in the floor frame F (z up from the fitted floor, origin on it)."""

    points_F: np.ndarray          # (n, 3) map points
    boxes: list                   # scanmap.obstacles.Box in the scene's frame (obstacles.json)
    boxes_F: list                 # (8, 3) corners per box
    cams_F: np.ndarray            # (m, 3) camera positions of the used frames
    cam_t: np.ndarray             # (m,) their times
    corr_mm: np.ndarray           # (m,) registration correction of each used frame
    flagged: np.ndarray           # (m,) bool: the tracker check flagged the frame
    T_world_floor: np.ndarray     # (4, 4)
    ply_comments: dict
    scene_frame: str = "map"      # frame of obstacles.json (the box table's coordinates)


def floor_frame(normal, offset: float) -> np.ndarray:
    """T_world_floor (4, 4) of the plane n.x + d = 0: z along n, origin the plane point nearest the map
    origin, x the map's x projected onto the plane (the views stay close to the map's axes)."""
    n = np.asarray(normal, dtype=float)
    n = n / np.linalg.norm(n)
    x = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = x - (x @ n) * n
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, np.cross(n, x), n])
    T[:3, 3] = -float(offset) * n
    return T


def _to_F(T_world_floor: np.ndarray, p_world: np.ndarray) -> np.ndarray:
    return (np.asarray(p_world, dtype=float) - T_world_floor[:3, 3]) @ T_world_floor[:3, :3]


def load_result_view(out: Path, report: dict) -> ResultView:
    """Read the folder's map, obstacles and camera path into a ResultView (floor frame)."""
    from scanmap import geometry
    from scanmap.obstacles import ObstacleScene

    from .export.ply import load_ply

    v, comments = load_ply(out / "map.ply")
    points = np.stack([v["x"], v["y"], v["z"]], axis=1).astype(np.float64)
    scene = None
    if (out / "obstacles.json").exists():
        scene = ObstacleScene.from_dict(json.loads((out / "obstacles.json").read_text()))
    T_scene_map = _scene_from_map(scene, comments.get("frame", "map"), report)
    points = points @ T_scene_map[:3, :3].T + T_scene_map[:3, 3]
    floor = next((p for p in (scene.planes if scene else []) if p.name == "floor"), None)
    T_wf = floor_frame(floor.normal, floor.offset) if floor is not None else np.eye(4)
    cams = np.zeros((0, 8))
    if (out / "camera_poses.txt").exists():
        cams = np.loadtxt(out / "camera_poses.txt", comments="#", ndmin=2).reshape(-1, 8)
    used = [f for f in report.get("frames_detail", []) if f.get("used")]
    corr = np.array([f.get("correction_mm", 0.0) for f in used], float)
    flagged = np.array([bool(set(f.get("flags") or []) - NOT_FAULTS) for f in used], bool)
    if len(used) != len(cams):  # an older or foreign report: draw the path without the per-frame data
        corr, flagged = np.zeros(len(cams)), np.zeros(len(cams), bool)
    p_cam = geometry.T_from_pose7(cams[:, 1:4], cams[:, 4:8])[:, :3, 3] if len(cams) else np.zeros((0, 3))
    p_cam = p_cam @ T_scene_map[:3, :3].T + T_scene_map[:3, 3]  # camera_poses.txt is in the map frame
    boxes = list(scene.boxes) if scene else []
    return ResultView(_to_F(T_wf, points), boxes, [_to_F(T_wf, b.corners()) for b in boxes],
                      _to_F(T_wf, p_cam), cams[:, 0], corr, flagged, T_wf, comments,
                      scene.frame if scene else "map")


def _scene_from_map(scene, map_frame: str, report: dict) -> np.ndarray:
    """T_scene_map (4, 4): the obstacles may be exported in another frame than the map (floor, robot);
    the obstacles stage records the transform in report.json (obstacles.T_frame_map)."""
    if scene is None or scene.frame == map_frame:
        return np.eye(4)
    T = (report.get("obstacles") or {}).get("T_frame_map")
    if T is None:
        warn(f"obstacles are in frame {scene.frame!r}, the map in {map_frame!r}, and report.json has no "
             "obstacles.T_frame_map: the pictures draw them as if in one frame")
        return np.eye(4)
    return np.asarray(T, dtype=float).reshape(4, 4)


def report_config(report: dict) -> ReportConfig:
    """The [report] section the reconstruction ran with (report.json's config), or the defaults for a
    report.json without one; a section this version cannot read warns and falls back to the defaults."""
    values = (report.get("config") or {}).get("report")
    if not isinstance(values, dict):
        return ReportConfig()
    from scanmap.config import load_config
    from scanmap.errors import ConfigError

    try:
        return load_config(overrides={"report": values}).report
    except ConfigError as exc:
        warn(f"report.json's [report] section is not readable ({exc}): the verdict uses the default thresholds")
        return ReportConfig()


def below_floor_share(view: ResultView, depth: float) -> float:
    """Share of the map more than `depth` (m) under the fitted floor (boxes stand on the floor, so
    nothing there is in a box)."""
    if not len(view.points_F) or not view.boxes:
        return 0.0
    return float(np.mean(view.points_F[:, 2] < -depth))


def verdict(report: dict, evaluation: dict | None, below_floor: float = 0.0,
            cfg: ReportConfig | None = None) -> tuple[bool, list[str], list[str]]:
    """(usable for planning, reasons it is not, notes a user should know either way).

    below_floor: share of the map more than cfg.below_floor_m under the fitted floor (below_floor_share);
    cfg: the thresholds ([report])."""
    cfg = cfg or ReportConfig()
    problems, notes = [], []
    if below_floor > cfg.max_below_floor_share:
        problems.append(f"{100 * below_floor:.1f} % of the map lies more than {100 * cfg.below_floor_m:.0f} cm below "
                        "the fitted floor: the floor is doubtful (a table top?) and nothing under it is in a box")
    n, used = report.get("frames", 0), report.get("frames_used", 0)
    if not report.get("obstacles"):
        problems.append("no floor and no obstacles were found: there is nothing to plan around")
    if n and used < cfg.min_used_share * n:
        problems.append(f"only {used} of {n} frames could be placed: large parts of the cell may be missing")
    if report.get("map_points", 0) < cfg.min_map_points:
        problems.append(f"the map has only {report.get('map_points', 0)} points")
    checks = report.get("icp_check") or []
    bad = sum(not c.get("plausible", True) for c in checks)
    if checks and bad > cfg.max_implausible_share * len(checks):
        problems.append(f"{bad} of {len(checks)} leave-one-out ICP checks disagree with the poses")
    ev = (evaluation or {}).get("result", evaluation or {})
    cov = (ev.get("obstacles") or {}).get("obstacle_coverage")
    if cov is not None and np.isfinite(cov) and cov < cfg.min_obstacle_coverage:
        problems.append(f"the boxes hold only {100 * cov:.1f} % of the true obstacle surface (truth)")
    rmse = (ev.get("poses") or {}).get("position_rmse_mm")
    if rmse is not None and rmse > cfg.max_position_rmse_mm:
        problems.append(f"camera positions are {rmse:.1f} mm RMS off the truth")
    kinds: dict[str, int] = {}
    for e in report.get("faults", []):
        kinds[e.get("kind", "?")] = kinds.get(e.get("kind", "?"), 0) + 1
    if kinds:
        notes.append("tracker faults found and handled: " + ", ".join(f"{v} {k}" for k, v in kinds.items()))
    to = report.get("time_offset") or {}
    if to:
        sig = f" +- {1000 * to['time_offset_sigma_s']:.1f}" if to.get("time_offset_sigma_s") is not None else ""
        notes.append(f"camera-tracker time offset {1000 * to.get('time_offset_s', 0.0):.1f}{sig} ms ({to.get('status')})")
    rejected = (report.get("status_counts") or {}).get("rejected", 0)
    if rejected:
        notes.append(f"{rejected} frames rejected by the registration (left out of the map)")
    ob = report.get("obstacles") or {}
    if ob:
        notes.append(f"boxes are conservative: grown by {1000 * ob.get('margin_m', 0):.1f} mm on each side")
    if evaluation is None:
        notes.append("no ground truth was given: the figures above are the pipeline's own checks")
    return not problems, problems, notes


def box_rows(view: ResultView, report: dict) -> tuple[list[str], list[list]]:
    """Header and rows of the box table: the scene's geometry, joined by name with any per-box
    list the obstacles stage put into report.json (its scalar fields become extra columns)."""
    extra: dict[str, dict] = {}
    for value in (report.get("obstacles") or {}).values():
        if isinstance(value, list) and value and all(isinstance(x, dict) and "name" in x for x in value):
            extra = {x["name"]: x for x in value}
            break
    keys = sorted({k for x in extra.values() for k, v in x.items()
                   if k not in _BOX_COLUMNS_SHOWN and isinstance(v, (int, float, str, bool))})
    header = ["name", "x [m]", "y [m]", "z [m]", "size x [m]", "size y [m]", "size z [m]", "volume [m3]",
              "height above floor [m]", *keys]
    rows = []
    for box, c_F in zip(view.boxes, view.boxes_F):
        e = extra.get(box.name, {})
        rows.append([box.name, *np.round(box.center, 3).tolist(), *np.round(box.size, 3).tolist(),
                     round(box.volume, 4), round(float(c_F[:, 2].max()), 3),
                     *[_cell(e.get(k, "")) for k in keys]])
    return header, rows


_BOX_COLUMNS_SHOWN = {"name", "size", "centre", "center", "volume_m3"}  # the scene's own columns


def _cell(v):
    return "" if v is None else round(v, 4) if isinstance(v, float) else v


def _export_links(out: Path, report: dict) -> list[dict]:
    what = {"map": "fused map (PLY, float32, per-point fields)", "mesh": "TSDF mesh (PLY)",
            "camera_poses": "camera path (TUM: t tx ty tz qx qy qz qw)", "sdf": "Gazebo (SDF 1.9)",
            "urdf": "URDF (static world: Gazebo, PyBullet)", "mjcf": "MuJoCo (MJCF)",
            "moveit": "MoveIt planning scene (.scene)", "json": "obstacles (scanmap JSON)",
            "report_json": "this report, machine-readable", "stitching": "panorama stitching (JSON)",
            "octomap": "OctoMap occupancy tree (.bt)", "voxels": "occupancy voxels (binvox)"}
    files = dict(report.get("files") or {})
    files.setdefault("report_json", "report.json")
    for extra in ("evaluation.json", "stitching.json"):
        if (out / extra).exists():
            files.setdefault(extra.split(".")[0], extra)
    links = []
    for key, name in files.items():
        p = out / name
        if key != "report" and p.exists():
            links.append({"href": name, "what": what.get(key, key), "size": _size(p.stat().st_size)})
    return links


def _size(n: int) -> str:
    return f"{n / 1e6:.1f} MB" if n >= 1e6 else f"{n / 1e3:.0f} kB"


def _evaluation_rows(evaluation: dict | None) -> tuple[list[str], list[list]]:
    if not evaluation:
        return [], []
    columns = {k: v for k, v in evaluation.items() if isinstance(v, dict)} or {"result": evaluation}
    try:
        from .evaluate import ROWS
    except ImportError:
        return [], []
    rows = []
    for section, key, label, fmt in ROWS:
        cells = [_metric(columns[c], section, key, fmt) for c in columns]
        if any(c != "-" for c in cells):
            rows.append([label, *cells])
    return ["metric", *columns], rows


def _metric(d: dict, section: str, key: str, fmt: str) -> str:
    v = d.get(section, {})
    for k in key.split("."):
        v = v.get(k) if isinstance(v, dict) else None
    if not isinstance(v, (int, float)) or not np.isfinite(v):
        return "-"
    return f"{100 * v:.1f} %" if fmt == "pct" else fmt.format(v)


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text()) if path.exists() else None
    except json.JSONDecodeError as exc:
        warn(f"{path}: not valid JSON, left out of the report ({exc})")
        return None


def write_html(out, report: dict, cfg: ReportConfig | None = None) -> list[str]:
    """Write report.html and its pictures into the result folder `out`; returns the picture files.

    report: the content of report.json (it need not be written yet); cfg: the verdict's thresholds
    (default: the [report] section in report.json's config)."""
    from scanmap import __version__

    from .report_pictures import corrections_plot, map_views
    from .report_view3d import view3d_div

    out = Path(out)
    if not (out / "map.ply").exists():
        raise ScanmapError(f"{out}: no map.ply to report on")
    view = load_result_view(out, report)
    evaluation = _read_json(out / "evaluation.json")
    pictures = map_views(out, view)
    frames = report.get("frames_detail") or []
    if frames:
        pictures.append(corrections_plot(out, frames))
    cfg = cfg or report_config(report)
    usable, problems, notes = verdict(report, evaluation, below_floor_share(view, cfg.below_floor_m), cfg)
    box_header, boxes = box_rows(view, report)
    eval_header, eval_rows = _evaluation_rows(evaluation)
    odd = [f for f in frames if f.get("status") != "tracker" or set(f.get("flags") or []) - NOT_FAULTS]
    context = {
        "odd_frames": odd, "not_faults": sorted(NOT_FAULTS),
        "segment_only": sum(bool(f.get("flags")) for f in frames) - sum(bool(f.get("flags")) for f in odd),
        "report": report, "version": __version__, "ply": view.ply_comments, "t0": frames[0]["t"] if frames else 0.0,
        "max_boxes": ((report.get("config") or {}).get("obstacles") or {}).get("max_boxes"),
        "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "usable": usable, "problems": problems, "notes": notes, "pictures": pictures,
        "box_header": box_header, "boxes": boxes, "scene_frame": view.scene_frame, "eval_header": eval_header, "eval_rows": eval_rows,
        "links": _export_links(out, report), "view3d": view3d_div(view, cfg.view3d_points),
        "stitching": _stitching(out, report.get("stitching")),
        "reference": reference_panel(report, evaluation),
        "config_json": json.dumps(report.get("config", {}), indent=1, default=str),
    }
    (out / "report.html").write_text(_template().render(**context))
    return [p["file"] for p in pictures]


def reference_panel(report: dict, evaluation: dict | None, window_s: float = 2.0) -> dict | None:
    """The reference tracker's panel (report_reference.html.j2) from report.json's reference section,
    or None without one: its verdict and noise, one row per tracking frame it saw with the change of
    frame it explained and registration's corrections of the frames in the `window_s` after that
    change (small when the reference removed the switching bias; frames in a fault of their own left
    out), and the evaluation's after-loss camera errors when a truth was scored."""
    ref = report.get("reference")
    if not isinstance(ref, dict) or not ref:
        return None
    detail = report.get("frames_detail") or []
    t0 = float(detail[0].get("t", 0.0)) if detail else 0.0
    # frames in a fault of the camera tracker's own (a hold, a jump) are corrected for that, not for the bias
    frames = [f for f in detail if f.get("used") and not set(f.get("flags") or []) - NOT_FAULTS]
    t_f = np.array([f.get("t", np.nan) for f in frames], float)
    corr = np.array([f.get("correction_mm") or 0.0 for f in frames], float)
    segments = []
    for s in ref.get("segments") or []:
        tc = s.get("t_change")
        m = (t_f >= tc) & (t_f < tc + window_s) if tc is not None else np.zeros(len(t_f), bool)
        segments.append({**s, "t_start": s.get("t_start", t0) - t0, "t_end": s.get("t_end", t0) - t0,
                         "frames_after": int(m.sum()) if tc is not None else "-",
                         "corr_median_mm": float(np.median(corr[m])) if m.any() else None,
                         "corr_max_mm": float(corr[m].max()) if m.any() else None})
    poses = ((evaluation or {}).get("result", evaluation or {}) or {}).get("poses") or {}
    after = (poses.get("by_segment") or {}).get("after_loss") or {}
    after_loss = [(f"camera position error after the first loss, {name} (truth)", f"{after[k]:.2f} mm")
                  for k, name in (("position_rmse_mm", "RMSE"), ("position_max_mm", "max"))
                  if isinstance(after.get(k), (int, float))]
    keys = ("used", "reason", "serial", "noise_mm", "noise_deg", "jitter_mm", "moved_mm", "jumps", "steps",
            "losses", "frame_changes", "camera_smoothing")
    return {**{k: ref.get(k) for k in keys}, "segments": segments, "after_loss": after_loss, "window_s": window_s}


def add_evaluation(out, doc: dict) -> Path | None:
    """Write a scored truth `doc` (`scanmap evaluate`'s JSON: {"result": ..., "baseline": ...}) into the
    result folder `out` as evaluation.json and rebuild its report.html with it; returns the page, or
    None when there is none to rebuild (no report.json or no page: a foreign folder, `report = false`).
    A folder that cannot be written warns: the evaluation itself is not lost (it is printed)."""
    import os

    import jinja2

    out = Path(out)
    try:
        tmp = out / "evaluation.json.tmp"
        tmp.write_text(json.dumps(doc, indent=1, default=float) + "\n")
        os.replace(tmp, out / "evaluation.json")
        report = _read_json(out / "report.json")
        if report is None or not (out / "report.html").exists():
            return None
        write_html(out, report)
    except (OSError, ScanmapError, jinja2.TemplateError) as exc:
        warn(f"{out}: evaluation not added to the result folder: {type(exc).__name__}: {exc}")
        return None
    return out / "report.html"


def _stitching(out: Path, info: dict | None) -> dict:
    """Panorama contact sheet and the pairs whose homography motion disagrees most with the tracker."""
    if not info or "panoramas" not in info:
        return {"status": str((info or {}).get("status", "not run"))}
    pairs = info.get("pairs", [])
    worst = sorted(pairs, key=lambda p: -(p.get("translation_mm") or 0))[:15]
    summary = [(k, f"{v:.3f}" if isinstance(v, float) else v) for k, v in (info.get("summary") or {}).items()
               if not isinstance(v, (dict, list))]
    return {"panoramas": [_relative(out, Path(p)) for p in info["panoramas"]],
            "pairs": len(pairs), "flagged": sum(bool(p.get("flagged")) for p in pairs), "summary": summary,
            "worst": worst}


def _relative(out: Path, p: Path) -> str:
    """A link to `p` that works from report.html, also when the result folder was moved or copied."""
    if not p.is_absolute():
        return p.as_posix()
    if p.is_relative_to(out.resolve()) or p.is_relative_to(out):
        return p.relative_to(out.resolve() if p.is_relative_to(out.resolve()) else out).as_posix()
    moved = out / p.parent.name / p.name
    return moved.relative_to(out).as_posix() if moved.exists() else p.as_uri()


def _template():
    import jinja2

    env = jinja2.Environment(loader=jinja2.PackageLoader("pipelines", "templates"),
                             autoescape=jinja2.select_autoescape(["html", "j2"]),
                             undefined=jinja2.StrictUndefined, trim_blocks=True, lstrip_blocks=True)
    env.filters["num"] = lambda v, fmt="{:.2f}": fmt.format(v) if isinstance(v, (int, float)) else "-"
    return env.get_template("report.html.j2")
