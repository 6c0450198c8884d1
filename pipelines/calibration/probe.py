"""Obstacles from points probed with a tracked tip: boxes, planes, spheres, cylinders.

Points are tip centres in the tracking frame (the map frame of the scans), so probed and scanned
obstacles land in one ObstacleScene and go through the same exporters.
"""
from __future__ import annotations

import csv
import io

import numpy as np
from scipy.optimize import least_squares

from scanmap import geometry as g
from scanmap.errors import ScanmapError
from scanmap.obstacles import Box, Cylinder, ObstacleScene, Plane, Sphere, validate_scene

from .pivot import MAX_FIT_NFEV, extent_m, fit_sphere

KINDS = {"box": 4, "plane": 3, "sphere": 4, "cylinder": 6}    # smallest number of points per kind
POINTS_HEADER = ["object", "kind", "x", "y", "z"]


def _unit(v, what):
    n = np.linalg.norm(v)
    if not np.isfinite(n) or n < 1e-6:
        raise ScanmapError(f"{what}: probed points are (nearly) coincident or collinear")
    return v / n


def box_from_points(p: np.ndarray, name: str = "box", margin: float = 0.0) -> Box:
    """Box from four probed points (4,3): p0-p1 one base edge, p2 anywhere on the opposite base edge (gives
    the width), p3 anywhere on the top face (gives the height, above or below the base)."""
    p = np.asarray(p, float)
    if p.shape != (4, 3):
        raise ScanmapError(f"box {name!r} needs exactly 4 points, got {len(p)}")
    ex = _unit(p[1] - p[0], f"box {name!r}")
    v = p[2] - p[0]
    ey = _unit(v - (v @ ex) * ex, f"box {name!r}")
    w = float((p[2] - p[0]) @ ey)
    ez = np.cross(ex, ey)
    h = float((p[3] - p[0]) @ ez)
    L = float(np.linalg.norm(p[1] - p[0]))
    if abs(h) < 1e-4:
        raise ScanmapError(f"box {name!r}: the fourth point lies in the base plane (height {h * 1e3:.2f} mm)")
    center = p[0] + ex * L / 2 + ey * w / 2 + ez * h / 2
    R = np.stack([ex, ey, ez], axis=1) if h > 0 else np.stack([ex, -ey, -ez], axis=1)
    return Box(name, g.make_T(R, center), np.array([L, w, abs(h)]) + 2 * margin)


def plane_from_points(p: np.ndarray, name: str = "plane", up=(0.0, 0.0, 1.0)) -> Plane:
    """Plane through >= 3 points (least squares for more). The normal follows the right-hand rule of the
    first three points (probe them counter-clockwise seen from the free side), except that a plane
    within 60 deg of horizontal has its normal pointing ``up``."""
    p = np.asarray(p, float)
    if len(p) < 3:
        raise ScanmapError(f"plane {name!r} needs at least 3 points, got {len(p)}")
    c = p.mean(axis=0)
    n_rh = _unit(np.cross(p[1] - p[0], p[2] - p[0]), f"plane {name!r}")
    n = np.linalg.svd(p - c)[2][-1] if len(p) > 3 else n_rh
    if n @ n_rh < 0:
        n = -n
    up = np.asarray(up, float)
    if abs(n @ up) > 0.5 and n @ up < 0:
        n = -n
    return Plane(name, n, -float(n @ c))


def sphere_from_points(p: np.ndarray, name: str = "sphere", margin: float = 0.0) -> Sphere:
    c, r, _ = fit_sphere(np.asarray(p, float))
    return Sphere(name, c, r + margin)


def _circle2d(q):
    M = np.hstack([2 * q, np.ones((len(q), 1))])
    sol, *_ = np.linalg.lstsq(M, (q ** 2).sum(1), rcond=None)
    return sol[:2], float(np.sqrt(max(sol[2] + sol[:2] @ sol[:2], 0.0)))


def cylinder_from_points(p: np.ndarray, name: str = "cylinder", margin: float = 0.0) -> Cylinder:
    """Cylinder through >= 6 surface points (probe rings at two heights or more); its length spans the
    probed points along the axis."""
    p = np.asarray(p, float)
    if len(p) < 6:
        raise ScanmapError(f"cylinder {name!r} needs at least 6 points, got {len(p)}")
    c0 = p.mean(axis=0)
    best = None
    for a in np.linalg.svd(p - c0)[2]:
        # a frame with z along the candidate axis; fit a circle to the projections, then refine all
        T0 = g.make_T(_frame_from_z(a), c0)
        q = (p - c0) @ T0[:3, :3]
        cc, r = _circle2d(q[:, :2])

        def fun(x):
            ax = _unit(np.array([x[0], x[1], 1.0]) @ T0[:3, :3].T, f"cylinder {name!r}")
            o = c0 + T0[:3, :3] @ np.array([x[2], x[3], 0.0])
            d = p - o
            return np.linalg.norm(d - np.outer(d @ ax, ax), axis=1) - x[4]
        # bounded: a point metres off the others (a typo) made each axis run scipy's 500 evaluations
        s = least_squares(fun, np.array([0.0, 0.0, cc[0], cc[1], r]), max_nfev=MAX_FIT_NFEV)
        if s.status > 0 and (best is None or s.cost < best[0]):
            best = (s.cost, s.x, T0)
    if best is None:
        raise ScanmapError(f"cylinder {name!r}: the fit did not converge within {MAX_FIT_NFEV} evaluations from any "
                           f"axis; its points span {extent_m(p):.3g} m: check them")
    _, x, T0 = best
    ax = _unit(np.array([x[0], x[1], 1.0]) @ T0[:3, :3].T, f"cylinder {name!r}")
    o = c0 + T0[:3, :3] @ np.array([x[2], x[3], 0.0])
    s = (p - o) @ ax
    center = o + ax * (s.max() + s.min()) / 2
    length = float(s.max() - s.min())
    if length < 1e-3:
        raise ScanmapError(f"cylinder {name!r}: points span only {length * 1e3:.2f} mm along the axis; probe two rings")
    return Cylinder(name, g.make_T(_frame_from_z(ax), center), abs(float(x[4])) + margin, length + 2 * margin)


def _frame_from_z(z):
    z = z / np.linalg.norm(z)
    ref = np.array([1.0, 0, 0]) if abs(z[0]) < 0.9 else np.array([0, 1.0, 0])
    x = np.cross(ref, z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def parse_points_csv(text: str, source: str = "points") -> list[tuple[str, str, np.ndarray]]:
    """``object,kind,x,y,z`` rows (metres, tracking frame), grouped by object in first-seen order.
    Returns [(object, kind, points (n,3))]."""
    try:
        rows = list(csv.reader(io.StringIO(text)))
    except csv.Error as exc:       # e.g. a field over csv's 128 KiB limit
        raise ScanmapError(f"{source}: not a readable CSV: {exc}") from None
    header = [h.strip() for h in (rows[0] if rows else [])]
    if header[:5] != POINTS_HEADER:
        # repr: a quote left open makes the header one field holding every line
        raise ScanmapError(f"{source}: header must be {','.join(POINTS_HEADER)}, got {','.join(header)[:80]!r}")
    groups: dict[str, tuple[str, list]] = {}
    for lineno, row in enumerate(rows[1:], start=2):
        if not row or not "".join(row).strip():
            continue
        try:
            obj, kind = row[0].strip(), row[1].strip().lower()
            xyz = [float(v) for v in row[2:5]]
            if len(xyz) != 3:
                raise ValueError
        except (ValueError, IndexError):
            raise ScanmapError(f"{source}:{lineno}: bad row {','.join(row)[:80]!r}") from None
        if kind not in KINDS:
            raise ScanmapError(f"{source}:{lineno}: unknown kind {kind!r} (box, plane, sphere, cylinder)")
        if not np.all(np.isfinite(xyz)):
            raise ScanmapError(f"{source}:{lineno}: non-finite coordinate")
        if obj in groups and groups[obj][0] != kind:
            raise ScanmapError(f"{source}:{lineno}: object {obj!r} is both {groups[obj][0]} and {kind}")
        groups.setdefault(obj, (kind, []))[1].append(xyz)
    return [(o, k, np.array(pts)) for o, (k, pts) in groups.items()]


def format_points_csv(groups) -> str:
    lines = [",".join(POINTS_HEADER)]
    for obj, kind, pts in groups:
        lines += [f"{obj},{kind},{x:.6f},{y:.6f},{z:.6f}" for x, y, z in pts]
    return "\n".join(lines) + "\n"


def build_scene(groups, frame: str = "map", margin: float = 0.0, up=(0.0, 0.0, 1.0)) -> ObstacleScene:
    """ObstacleScene from [(object, kind, points)]; validated."""
    scene = ObstacleScene(frame=frame)
    for obj, kind, pts in groups:
        if kind == "box":
            scene.boxes.append(box_from_points(pts, obj, margin))
        elif kind == "plane":
            scene.planes.append(plane_from_points(pts, obj, up))
        elif kind == "sphere":
            scene.spheres.append(sphere_from_points(pts, obj, margin))
        elif kind == "cylinder":
            scene.cylinders.append(cylinder_from_points(pts, obj, margin))
        else:
            raise ScanmapError(f"unknown obstacle kind {kind!r}")
    validate_scene(scene)
    return scene


def transform_scene(scene: ObstacleScene, T_new_old: np.ndarray, frame: str) -> ObstacleScene:
    """The scene in another frame (e.g. the robot base via T_base_vr from hand-eye)."""
    T = np.asarray(T_new_old, float)
    R = T[:3, :3]
    out = ObstacleScene(frame=frame)
    out.boxes = [Box(b.name, T @ b.T_world_box, b.size.copy()) for b in scene.boxes]
    out.cylinders = [Cylinder(c.name, T @ c.T_world_cyl, c.radius, c.length) for c in scene.cylinders]
    out.spheres = [Sphere(s.name, g.transform_points(T, s.center[None])[0], s.radius) for s in scene.spheres]
    for pl in scene.planes:
        n = R @ pl.normal
        x0 = g.transform_points(T, (-pl.offset * pl.normal)[None])[0]
        out.planes.append(Plane(pl.name, n, -float(n @ x0)))
    return out


def assign_layout(points: np.ndarray, layout: list[str]) -> list[tuple[str, str, np.ndarray]]:
    """Split consecutive probed points (m,3) by a layout like ["table:box", "wall:plane", "post:cylinder:8"]
    (name:kind[:count]; the count defaults to the kind's minimum)."""
    groups, i = [], 0
    for item in layout:
        parts = item.split(":")
        if len(parts) not in (2, 3) or parts[1] not in KINDS:
            raise ScanmapError(f"bad layout item {item!r}: use name:kind[:count] with kind box, plane, sphere or cylinder")
        n = int(parts[2]) if len(parts) == 3 else KINDS[parts[1]]
        if n < KINDS[parts[1]]:
            raise ScanmapError(f"layout item {item!r}: a {parts[1]} needs at least {KINDS[parts[1]]} points")
        groups.append((parts[0], parts[1], points[i:i + n]))
        i += n
    if i != len(points):
        raise ScanmapError(f"the layout takes {i} points but {len(points)} were probed")
    return groups
