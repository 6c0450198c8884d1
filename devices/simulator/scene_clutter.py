"""The "clutter" scene family: a cell furnished the way real ones are, not the way a box extractor expects.

Drawn per seed (all sizes in metres): 3-15 groups, each one of
- shelf: 4 thin posts and 2-5 boards over open space, boards sometimes overhanging the posts;
- wall boards (against a wall only): cantilevered boards on thin brackets, nothing under them;
- chair (seat on four thin cylindrical legs, often a backrest on two posts), stool (round seat on three or
  four splayed legs: cylinders whose axes are not vertical);
- desk: a top on four legs carrying a monitor (base, stand, a thin tilted screen slab), a keyboard and
  small items (cups, boxes of 5-20 cm), each its own obstacle;
- pipe (a horizontal or sloped cylinder of 1-8 cm radius on two posts, sometimes a parallel second one),
  cable (1-3 cylinders of 4-15 mm radius lying on the floor);
- crate: a box turned about a random axis, resting on its lowest corner;
- guard: an L- or U-shaped machine guard of thin panels, often lifted off the floor and with a machine
  block inside it; machine: a non-convex solid (a base, a tower, sometimes an overhanging hood);
- box: upright, edges log-uniform in 5 cm-1.2 m (height up to 2 m); small: a 5-15 cm box or cylinder.
Groups stand near the origin (within `obstacle_radius`, which the camera path circles 1-1.6 m outside)
or against the fence (0-3 cm in front of a wall, at least 0.5 m outside the path's loop). The fence: four
walls facing the origin, turned by up to 20 deg together, in 60 % of cells one wall a further 5-15 deg off
square, one side missing in 30 % of cells (the floor then reaches 2 m beyond the fence). Every part is a
box or a cylinder with any 4x4 pose (docs/truth-format.md).
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from devices.simulator.scene import Obstacle, Part, assemble_scene, part_mesh, place_circles, robot_in_cell

MIN_GROUPS, MAX_GROUPS = 3, 15
PATH_OUTSIDE = 1.6        # m: the camera loop (path.py) stays within obstacle_radius + 1.6
WALL_ITEM_CLEARANCE = 0.5  # m between the loop's outer bound and an item against a wall
WALL_T = 0.04


def _pose(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def _rz(a: float) -> np.ndarray:
    return Rotation.from_euler("z", a).as_matrix()


def box(size, t, R=None) -> Part:
    return Part("box", _pose(np.eye(3) if R is None else R, t), size=np.asarray(size, float))


def cyl(radius: float, length: float, t, R=None) -> Part:
    return Part("cylinder", _pose(np.eye(3) if R is None else R, t), radius=float(radius), length=float(length))


def cyl_between(radius: float, a, b) -> Part:
    """A cylinder whose axis runs from point a to point b."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    d = b - a
    R = Rotation.align_vectors([d], [[0.0, 0.0, 1.0]])[0].as_matrix()
    return cyl(radius, float(np.linalg.norm(d)), (a + b) / 2, R)


def _loguniform(rng, lo: float, hi: float, size=None):
    return np.exp(rng.uniform(np.log(lo), np.log(hi), size))


def _vertices(parts: list[Part]) -> np.ndarray:
    return np.vstack([part_mesh(p)[0] for p in parts])


# ---------------------------------------------------------------------------------------------- groups
# Each returns [(kind, parts)] in a local frame: floor z = 0, depth along local y (+y = away from a wall).

def _shelf(rng):
    w, d, h = rng.uniform(0.5, 1.8), rng.uniform(0.25, 0.6), rng.uniform(0.8, 2.0)
    post, bt = rng.uniform(0.02, 0.05), rng.uniform(0.015, 0.04)
    parts = [box((post, post, h), (sx * (w - post) / 2, sy * (d - post) / 2, h / 2))
             for sx in (-1, 1) for sy in (-1, 1)]
    over = rng.uniform(0.03, 0.15) if rng.uniform() < 0.4 else 0.0      # boards reaching past the posts
    for z in np.linspace(rng.uniform(0.05, 0.35), h - bt / 2, int(rng.integers(2, 6))):
        parts.append(box((w, d + over, bt), (0.0, over / 2, z)))
    return [("shelf", parts)]


def _wall_boards(rng):
    w, parts = rng.uniform(0.4, 1.5), []
    for z in np.sort(rng.uniform(0.6, 1.9, int(rng.integers(1, 4)))):
        d, bt = rng.uniform(0.15, 0.4), rng.uniform(0.02, 0.04)
        parts.append(box((w, d, bt), (0.0, d / 2, z)))
        for sx in (-1, 1):        # brackets under the board's ends, against the wall
            parts.append(box((0.02, 0.6 * d, 0.12), (sx * (w / 2 - 0.05), 0.3 * d, z - bt / 2 - 0.06)))
    return [("wall_boards", parts)]


def _chair(rng):
    s, st, sh = rng.uniform(0.38, 0.5), rng.uniform(0.02, 0.06), rng.uniform(0.42, 0.5)
    r = rng.uniform(0.008, 0.02)
    legs = [(sx * (s / 2 - 0.03), sy * (s / 2 - 0.03)) for sx in (-1, 1) for sy in (-1, 1)]
    parts = [box((s, s, st), (0.0, 0.0, sh - st / 2))]
    parts += [cyl(r, sh - st, (x, y, (sh - st) / 2)) for x, y in legs]
    if rng.uniform() < 0.7:
        bh = rng.uniform(0.25, 0.4)
        parts.append(box((s, 0.02, bh), (0.0, -s / 2 + 0.01, sh + 0.1 + bh / 2)))
        parts += [cyl(r, 0.1 + bh, (x, y, sh + (0.1 + bh) / 2)) for x, y in legs if y < 0]
    return [("chair", parts)]


def _stool(rng):
    rs, st, h = rng.uniform(0.14, 0.2), rng.uniform(0.03, 0.05), rng.uniform(0.45, 0.8)
    n, rf, rl = int(rng.integers(3, 5)), rng.uniform(0.18, 0.28), rng.uniform(0.01, 0.018)
    parts = [cyl(rs, st, (0.0, 0.0, h - st / 2))]
    for a in rng.uniform(0, 2 * np.pi) + 2 * np.pi * np.arange(n) / n:
        foot = np.array([rf * np.cos(a), rf * np.sin(a), rl])
        top = np.array([0.6 * rs * np.cos(a), 0.6 * rs * np.sin(a), h - st])
        parts.append(cyl_between(rl, foot, top))
    return [("stool", parts)]


def _desk(rng):
    sx, sy, t, h = rng.uniform(0.8, 1.8), rng.uniform(0.5, 0.9), rng.uniform(0.02, 0.05), rng.uniform(0.7, 0.78)
    leg = rng.uniform(0.03, 0.06)
    out = [("desk", [box((sx, sy, t), (0.0, 0.0, h - t / 2))]
            + [box((leg, leg, h - t), (ix * (sx / 2 - leg), iy * (sy / 2 - leg), (h - t) / 2))
               for ix in (-1, 1) for iy in (-1, 1)])]
    if rng.uniform() < 0.85:      # a monitor at the back: base plate, stand, thin tilted screen
        mx, ph = rng.uniform(-sx / 4, sx / 4), rng.uniform(0.1, 0.25)
        sw, sd, shh = rng.uniform(0.45, 0.7), rng.uniform(0.015, 0.04), rng.uniform(0.28, 0.42)
        tilt = Rotation.from_euler("x", np.deg2rad(rng.uniform(-15, 5))).as_matrix()
        y0 = -sy / 2 + 0.15
        out.append(("monitor", [box((0.22, 0.16, 0.012), (mx, y0, h + 0.006)),
                                box((0.04, 0.03, ph), (mx, y0, h + 0.012 + ph / 2)),
                                box((sw, sd, shh), (mx, y0 + 0.03, h + 0.012 + ph + shh / 2 - 0.05), tilt)]))
    if rng.uniform() < 0.7:
        kt = rng.uniform(0.015, 0.03)
        out.append(("keyboard", [box((rng.uniform(0.3, 0.45), rng.uniform(0.12, 0.16), kt),
                                     (rng.uniform(-0.1, 0.1) * sx, sy / 2 - 0.15, h + kt / 2))]))
    for end in rng.permutation([-1, 1])[: int(rng.integers(0, 3))]:     # small items at the desk's ends
        x, y = end * (sx / 2 - rng.uniform(0.08, 0.15)), rng.uniform(-sy / 3, sy / 3)
        if rng.uniform() < 0.5:
            ch = rng.uniform(0.08, 0.12)
            out.append(("item", [cyl(rng.uniform(0.03, 0.05), ch, (x, y, h + ch / 2))]))
        else:
            e = _loguniform(rng, 0.05, 0.2, 3) * np.array([0.6, 0.6, 1.0])
            out.append(("item", [box(e, (x, y, h + e[2] / 2), _rz(rng.uniform(0, np.pi)))]))
    return out


def _pipe(rng):
    r, L, h1 = rng.uniform(0.01, 0.08), rng.uniform(0.6, 2.0), rng.uniform(0.3, 1.4)
    h2 = float(np.clip(h1 + L * np.tan(np.deg2rad(rng.uniform(-25, 25))), 0.15, 1.8))
    rp = rng.uniform(0.015, 0.03)
    parts = [cyl_between(r, (-L / 2, 0, h1), (L / 2, 0, h2)),
             cyl(rp, h1 - r, (-L / 2 + 0.05, 0, (h1 - r) / 2)), cyl(rp, h2 - r, (L / 2 - 0.05, 0, (h2 - r) / 2))]
    if rng.uniform() < 0.5:       # a second, thinner line beside the first
        dy, r2 = rng.uniform(0.06, 0.15), rng.uniform(0.008, 0.03)
        parts.append(cyl_between(r2, (-L / 2, dy, h1 + r2 - r), (L / 2, dy, h2 + r2 - r)))
    return [("pipe", parts)]


def _cable(rng):
    parts = []
    for _ in range(int(rng.integers(1, 4))):
        r, L, a = rng.uniform(0.004, 0.015), rng.uniform(0.5, 2.0), rng.uniform(0, np.pi)
        c = rng.uniform(-0.3, 0.3, 2)
        d = np.array([np.cos(a), np.sin(a)]) * L / 2
        parts.append(cyl_between(r, (*(c - d), r), (*(c + d), r)))
    return [("cable", parts)]


def _crate(rng):
    size = rng.uniform(0.2, 0.8, 3)
    R = Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix()
    part = box(size, (0.0, 0.0, 0.0), R)
    part.T_world_part[2, 3] = -_vertices([part])[:, 2].min()      # resting on its lowest corner
    return [("crate", [part])]


def _guard(rng):
    th, h, lift = rng.uniform(0.015, 0.05), rng.uniform(0.6, 1.8), rng.uniform(0, 0.2) * (rng.uniform() < 0.6)
    a, b = rng.uniform(0.6, 1.6), rng.uniform(0.4, 1.2)
    z = lift + (h - lift) / 2
    panels = [box((a, th, h - lift), (a / 2, th / 2, z)), box((th, b, h - lift), (th / 2, b / 2, z))]
    if rng.uniform() < 0.4:       # U-shaped
        panels.append(box((th, b, h - lift), (a - th / 2, b / 2, z)))
    out = [("guard", panels)]
    if rng.uniform() < 0.5:       # the machine it guards, in the guard's inner corner
        mx, my, mh = rng.uniform(0.25, a - 0.15), rng.uniform(0.2, b - 0.1), rng.uniform(0.4, 1.2)
        out.append(("machine", [box((mx, my, mh), (th + 0.05 + mx / 2, th + 0.05 + my / 2, mh / 2))]))
    return out


def _machine(rng):
    A, B, h1 = rng.uniform(0.5, 1.4), rng.uniform(0.4, 1.0), rng.uniform(0.3, 0.9)
    a, h2 = rng.uniform(0.2, 0.5) * A, rng.uniform(0.4, 1.0)
    parts = [box((A, B, h1), (0, 0, h1 / 2)), box((a, B, h2), (A / 2 - a / 2, 0, h1 + h2 / 2))]
    if rng.uniform() < 0.5:       # a hood over the base from the tower's top
        hl = rng.uniform(0.3, 0.8) * A
        parts.append(box((hl, 0.8 * B, 0.04), (A / 2 - a - hl / 2, 0, h1 + h2 - 0.02)))
    return [("machine", parts)]


def _box(rng):
    sx, sy = _loguniform(rng, 0.05, 1.2, 2)
    h = _loguniform(rng, 0.05, 2.0)
    return [("box", [box((sx, sy, h), (0, 0, h / 2))])]


def _small(rng):
    e = rng.uniform(0.05, 0.15, 3)
    if rng.uniform() < 0.5:
        return [("small", [cyl(e[0] / 2, e[2], (0, 0, e[2] / 2))])]
    return [("small", [box(e, (0, 0, e[2] / 2))])]


CENTRAL = {"shelf": _shelf, "chair": _chair, "stool": _stool, "desk": _desk, "pipe": _pipe, "cable": _cable,
           "crate": _crate, "guard": _guard, "machine": _machine, "box": _box, "small": _small}
AGAINST_WALL = {"shelf": _shelf, "wall_boards": _wall_boards, "box": _box, "chair": _chair, "small": _small,
                "desk": _desk}


# ---------------------------------------------------------------------------------------------- layout

def _moved(groups, R: np.ndarray, t) -> list:
    """The groups' parts carried by the rigid motion (R, t)."""
    M = _pose(R, t)
    return [(kind, [Part(p.kind, M @ p.T_world_part, p.size, p.radius, p.length) for p in parts])
            for kind, parts in groups]


def _centred(groups) -> tuple[list, float]:
    """The groups moved so their xy bounding box is centred on the origin, and their footprint radius."""
    v = _vertices([p for _, parts in groups for p in parts])
    c = (v[:, :2].min(0) + v[:, :2].max(0)) / 2
    groups = _moved(groups, np.eye(3), (-c[0], -c[1], 0.0))
    return groups, float(np.hypot(*(v[:, :2] - c).T).max())


def _draw_wall_group(rng, max_depth: float = 0.9):
    """A group for a wall and its local extents (xmin, xmax, ymin, ymax); redrawn if deeper than max_depth."""
    for _ in range(20):
        groups = AGAINST_WALL[rng.choice(list(AGAINST_WALL))](rng)
        v = _vertices([p for _, parts in groups for p in parts])
        if np.ptp(v[:, 1]) <= max_depth:
            return groups, (v[:, 0].min(), v[:, 0].max(), v[:, 1].min(), v[:, 1].max())
    return _small(rng), (-0.08, 0.08, -0.08, 0.08)     # pragma: no cover - a small item always fits


def fence_lines(rng, outer: float, depth: np.ndarray) -> np.ndarray:
    """(4, 4) wall lines nx, ny, d, present (inside: n . xy <= d): the walls face the origin, turned by up
    to 20 deg together and one of them (60 % of cells) 5-15 deg more; a wall with items of `depth` (m,
    0 = none) stands far enough behind them, and one wall without items is missing in 30 % of cells."""
    phi = rng.uniform(-0.35, 0.35) + np.pi / 2 * np.arange(4)
    if rng.uniform() < 0.6:       # one wall off square by 5-15 deg
        phi[rng.integers(4)] += np.deg2rad(rng.uniform(5, 15)) * rng.choice([-1, 1])
    d = np.where(depth > 0, outer + WALL_ITEM_CLEARANCE + depth + rng.uniform(0.1, 0.4, 4),
                 outer + rng.uniform(0.6, 1.1, 4))
    present = np.ones(4)
    free = np.flatnonzero(depth == 0)
    if len(free) and rng.uniform() < 0.3:
        present[rng.choice(free)] = 0.0
    return np.c_[np.cos(phi), np.sin(phi), d, present]


def fence_corners(lines: np.ndarray) -> np.ndarray:
    """(4, 2) corner k = where wall k meets wall k + 1."""
    return np.array([np.linalg.solve(lines[[k, (k + 1) % 4], :2], lines[[k, (k + 1) % 4], 2]) for k in range(4)])


def _walls(lines: np.ndarray, height: float) -> list[tuple[str, list[Part]]]:
    """The present walls as thin boxes from corner to corner, just outside their lines."""
    corners = fence_corners(lines)
    out = []
    for k in range(4):
        if not lines[k, 3]:
            continue
        a, b = corners[k - 1], corners[k]
        u = (b - a) / np.linalg.norm(b - a)
        c = (a + b) / 2 + lines[k, :2] * WALL_T / 2
        out.append(("wall", [box((np.linalg.norm(b - a) + 2 * WALL_T, WALL_T, height), (c[0], c[1], height / 2),
                                 _rz(np.arctan2(u[1], u[0])))]))
    return out


def _along_wall(rng, lines, k: int, ext, taken: list, margin: float):
    """The motion (R, t) putting a group of local extents `ext` with its back against wall k, at a free
    place along it (intervals in `taken[k]`), or None."""
    corners = fence_corners(lines)
    a, b = corners[k - 1], corners[k]
    half = np.linalg.norm(b - a) / 2
    lo, hi = -half + margin - ext[0], half - margin - ext[1]
    for _ in range(50):
        if lo >= hi:
            return None
        s = rng.uniform(lo, hi)
        if all(s + ext[1] + 0.05 < s0 or s + ext[0] - 0.05 > s1 for s0, s1 in taken[k]):
            taken[k].append((s + ext[0], s + ext[1]))
            n = lines[k, :2]
            psi = np.arctan2(n[1], n[0]) + np.pi / 2      # local +y = -n (into the cell), local x along the wall
            along = np.array([np.cos(psi), np.sin(psi)])
            # the back (local y = ymin) `gap` in front of the wall's line n . xy = d
            t = (a + b) / 2 + s * along + (ext[2] - rng.uniform(0.0, 0.03)) * n
            return _rz(psi), (t[0], t[1], 0.0)
    return None


def _central(rng, kinds: list[str], robot: bool):
    """The central groups, each turned by a random yaw and placed on non-overlapping footprints 10 cm
    apart; the robot's reach last (popped by the caller). Returns groups, placed (x, y, r)."""
    groups, radii = [], []
    for k in kinds:
        g, r = _centred(_moved(CENTRAL[k](rng), _rz(rng.uniform(-np.pi, np.pi)), (0, 0, 0)))
        groups.append(g)
        radii.append(r)
    if robot:
        from devices.simulator.robot_arm import REACH_RADIUS
        radii.append(REACH_RADIUS)
    placed = place_circles(rng, radii, gap=0.1, attempts=20_000)
    return [_moved(g, np.eye(3), (x, y, 0.0)) for g, (x, y, _) in zip(groups, placed)], placed


def _against_walls(rng, n: int, outer: float):
    """n groups against the fence (some may not fit and are left out) and the fence's lines."""
    drawn = [_draw_wall_group(rng) for _ in range(n)]
    wall_of = rng.integers(0, 4, n)
    depth = np.zeros(4)
    for (_, ext), k in zip(drawn, wall_of):
        depth[k] = max(depth[k], ext[3] - ext[2])
    lines = fence_lines(rng, outer, depth)
    margin = 0.3 + depth.max()          # keep clear of the corners, where the next wall's items stand
    taken: list[list] = [[] for _ in range(4)]
    out = []
    for (g, ext), k in zip(drawn, wall_of):
        motion = _along_wall(rng, lines, int(k), ext, taken, margin)
        if motion is not None:
            out.append(_moved(g, *motion))
    return out, lines


def make_clutter_scene(seed: int, n_groups: int | None = None, robot: bool = False):
    """A clutter cell (module docstring): n_groups (3..15, default drawn) groups, some against the fence;
    with `robot`, a robot arm among the central ones."""
    rng = np.random.default_rng([seed, 1601])
    n = int(n_groups if n_groups is not None else rng.integers(MIN_GROUPS, MAX_GROUPS + 1))
    if not MIN_GROUPS <= n <= MAX_GROUPS:
        from scanmap.errors import ScanmapError
        raise ScanmapError(f"clutter scene: group count must be {MIN_GROUPS}..{MAX_GROUPS}, got {n}")
    n_wall = int(rng.integers(0, min(5, n - 2) + 1))
    kinds = [str(k) for k in rng.choice(list(CENTRAL), n - n_wall)]
    groups, placed = _central(rng, kinds, robot)
    arm = None
    if robot:
        x, y, _ = placed.pop()
        arm = robot_in_cell(seed, x, y)
    obstacle_radius = max(float(np.hypot(x, y) + r) for x, y, r in placed)
    wall_groups, lines = _against_walls(rng, n_wall, obstacle_radius + PATH_OUTSIDE)
    members = [m for g in groups + wall_groups for m in g] + _walls(lines, rng.uniform(1.4, 2.2))
    obstacles = [Obstacle(i + 1, f"{kind}_{i + 1}", kind, parts) for i, (kind, parts) in enumerate(members)]
    corners = fence_corners(lines)
    half_extent = tuple(np.abs(corners).max(axis=0))
    floor_margin = 0.2 if lines[:, 3].all() else 2.0     # an open side: the floor goes on beyond it
    return assemble_scene(seed, obstacles, half_extent, obstacle_radius, arm, "clutter", lines, floor_margin)
