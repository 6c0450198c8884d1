"""A random robot cell per seed: floor, fence walls, 4-8 obstacles, and a reflectivity texture.

Scene families (`scenes.make_scene(..., family=)`): "classic" (this module: a table, a pedestal, upright boxes, a
four-wall fence), "clutter" (scene_clutter.py: shelves, chairs, desks with monitors, pipes, tipped crates,
machine guards, items against a fence that need not be square or closed), "mixed" (one of the two per seed).

The reflectivity is a function of the WORLD position (and of the surface label), so a surface point
looks the same from every view: amplitude images carry stable features (blobs, stripes, speckle at
several scales) that SIFT can match across frames.

Labels: 0 = floor, 1..n = obstacles (fence walls included). An obstacle is made of one or more parts
(a table is a top and four legs), each a box or a cylinder.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

FLOOR_LABEL = 0


@dataclass
class Part:
    """One solid primitive of an obstacle. kind "box": size (3,) full edges; kind "cylinder": radius, length
    along the local z axis. T_world_part (4,4) places the centre."""
    kind: str
    T_world_part: np.ndarray
    size: np.ndarray | None = None
    radius: float = 0.0
    length: float = 0.0

    @property
    def volume(self) -> float:
        if self.kind == "box":
            return float(np.prod(self.size))
        return float(np.pi * self.radius ** 2 * self.length)

    def to_dict(self) -> dict:
        d = {"type": self.kind, "T_world_part": self.T_world_part.tolist()}
        if self.kind == "box":
            d["size"] = [float(s) for s in self.size]
        else:
            d["radius"] = float(self.radius)
            d["length"] = float(self.length)
        return d

    @staticmethod
    def from_dict(d: dict) -> "Part":
        T = np.asarray(d["T_world_part"], dtype=float)
        if d["type"] == "box":
            return Part("box", T, size=np.asarray(d["size"], dtype=float))
        return Part("cylinder", T, radius=float(d["radius"]), length=float(d["length"]))


@dataclass
class Obstacle:
    id: int
    name: str
    kind: str            # classic: "box", "table", "pedestal", "wall"; clutter: scene_clutter.py's kinds, "wall"
    parts: list[Part]

    @property
    def volume(self) -> float:
        return sum(p.volume for p in self.parts)

    def to_dict(self) -> dict:
        return {"id": self.id, "name": self.name, "kind": self.kind, "volume_m3": self.volume,
                "parts": [p.to_dict() for p in self.parts]}

    @staticmethod
    def from_dict(d: dict) -> "Obstacle":
        return Obstacle(int(d["id"]), d["name"], d["kind"], [Part.from_dict(p) for p in d["parts"]])


@dataclass
class Texture:
    """Per-label reflectivity parameters; evaluated by `reflectivity`."""
    seed: int
    base: np.ndarray          # (L,) base reflectivity per label
    stripe_k: np.ndarray      # (L,3) stripe wave vector (rad/m); zero = no stripes
    blob_scale: np.ndarray    # (L,) metres
    speckle: np.ndarray       # (L,) speckle strength


@dataclass
class Scene:
    seed: int
    vertices: np.ndarray      # (V,3) float64, world frame (floor z = 0)
    triangles: np.ndarray     # (F,3) int32
    tri_label: np.ndarray     # (F,) int32
    obstacles: list[Obstacle]
    half_extent: tuple[float, float]   # fence half-lengths in x and y
    obstacle_radius: float    # obstacles lie within this distance of the origin (xy)
    texture: Texture
    label_names: dict[int, str] = field(default_factory=dict)
    robot: object = None      # devices.simulator.robot_arm.RobotInCell (label robot_label), not an obstacle
    robot_label: int = -1
    family: str = "classic"   # the scene family drawn ("classic" or "clutter")
    fence: np.ndarray | None = None   # clutter: (k,4) wall lines nx, ny, d, present (inside: n . xy <= d)

    def reflectivity(self, p_world: np.ndarray, label: np.ndarray) -> np.ndarray:
        return reflectivity(self.texture, p_world, label)

    def raycasting_scene(self):
        import open3d as o3d
        rc = o3d.t.geometry.RaycastingScene()
        rc.add_triangles(o3d.core.Tensor(self.vertices.astype(np.float32)),
                         o3d.core.Tensor(self.triangles.astype(np.uint32)))
        return rc

    def obstacle_raycasting_scene(self):
        """RaycastingScene of the obstacle surfaces only (walls included, floor excluded)."""
        import open3d as o3d
        keep = self.tri_label > FLOOR_LABEL
        rc = o3d.t.geometry.RaycastingScene()
        rc.add_triangles(o3d.core.Tensor(self.vertices.astype(np.float32)),
                         o3d.core.Tensor(self.triangles[keep].astype(np.uint32)))
        return rc

    def legacy_mesh(self):
        import open3d as o3d
        mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(self.vertices),
                                         o3d.utility.Vector3iVector(self.triangles))
        mesh.compute_triangle_normals()
        return mesh


# ---------------------------------------------------------------------------------------------- meshes

def _box_mesh(size: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closed box, outward winding. Returns vertices (8,3), triangles (12,3)."""
    h = np.asarray(size, float) / 2.0
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) * h
    tris = np.array([[0, 1, 3], [0, 3, 2],      # -x
                     [4, 6, 7], [4, 7, 5],      # +x
                     [0, 4, 5], [0, 5, 1],      # -y
                     [2, 3, 7], [2, 7, 6],      # +y
                     [0, 2, 6], [0, 6, 4],      # -z
                     [1, 5, 7], [1, 7, 3]], np.int32)  # +z
    v = corners @ T[:3, :3].T + T[:3, 3]
    return v, tris


def _cylinder_mesh(radius: float, length: float, T: np.ndarray, n: int = 64) -> tuple[np.ndarray, np.ndarray]:
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ring = np.stack([radius * np.cos(a), radius * np.sin(a)], 1)
    bottom = np.c_[ring, np.full(n, -length / 2)]
    top = np.c_[ring, np.full(n, length / 2)]
    v = np.vstack([bottom, top, [[0, 0, -length / 2]], [[0, 0, length / 2]]])
    i = np.arange(n)
    j = (i + 1) % n
    side = np.vstack([np.c_[i, j, n + j], np.c_[i, n + j, n + i]])
    cb, ct = 2 * n, 2 * n + 1
    caps = np.vstack([np.c_[np.full(n, cb), j, i], np.c_[np.full(n, ct), n + i, n + j]])
    v = v @ T[:3, :3].T + T[:3, 3]
    return v, np.vstack([side, caps]).astype(np.int32)


def part_mesh(part: Part) -> tuple[np.ndarray, np.ndarray]:
    if part.kind == "box":
        return _box_mesh(part.size, part.T_world_part)
    return _cylinder_mesh(part.radius, part.length, part.T_world_part)


def _T(yaw: float = 0.0, t=(0.0, 0.0, 0.0)) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", yaw).as_matrix()
    T[:3, 3] = t
    return T


# ---------------------------------------------------------------------------------------------- layout

def _footprint_radius(obst_kind: str, dims: dict) -> float:
    if obst_kind in ("pedestal", "robot"):
        return dims["radius"]
    return 0.5 * float(np.hypot(dims["sx"], dims["sy"]))


def _obstacle_specs(rng, n: int, robot: bool) -> list[tuple[str, dict]]:
    """(kind, dimensions) of each obstacle: a table, a pedestal, boxes; the robot's reach last."""
    specs = []
    for k in ["table", "pedestal"] + ["box"] * (n - 2):
        if k == "table":
            d = {"sx": rng.uniform(0.8, 1.4), "sy": rng.uniform(0.55, 0.9), "h": rng.uniform(0.7, 0.8)}
        elif k == "pedestal":
            d = {"radius": rng.uniform(0.15, 0.3), "h": rng.uniform(0.6, 1.1)}
        else:
            d = {"sx": rng.uniform(0.25, 0.9), "sy": rng.uniform(0.25, 0.9), "h": rng.uniform(0.2, 1.3)}
        specs.append((k, d))
    if robot:
        from devices.simulator.robot_arm import REACH_RADIUS

        specs.append(("robot", {"radius": REACH_RADIUS}))
    return specs


def _place_footprints(rng, specs) -> list[tuple[float, float, float]]:
    """(x, y, radius) per spec: rejection-sampled non-overlapping circles in a disk that grows if crowded."""
    return place_circles(rng, [_footprint_radius(k, d) for k, d in specs])


def place_circles(rng, radii, gap: float = 0.2, attempts: int = 2000) -> list[tuple[float, float, float]]:
    """(x, y, radius) per radius: circles at least `gap` apart, rejection-sampled in a disk that grows
    by 0.1 m every 200 failed attempts."""
    placed: list[tuple[float, float, float]] = []
    disk = 1.0
    for r in radii:
        for attempt in range(attempts):
            if attempt and attempt % 200 == 0:
                disk += 0.1
            rho = disk * np.sqrt(rng.uniform())
            phi = rng.uniform(0, 2 * np.pi)
            x, y = rho * np.cos(phi), rho * np.sin(phi)
            if all(np.hypot(x - px, y - py) > r + pr + gap for px, py, pr in placed):
                placed.append((x, y, r))
                break
        else:  # pragma: no cover - the disk keeps growing, so this cannot happen in practice
            raise RuntimeError("could not place obstacles")
    return placed


def _obstacle_parts(kind: str, d: dict, x: float, y: float, yaw: float) -> list[Part]:
    """The solid parts of one obstacle standing on the floor at (x, y), turned by yaw."""
    if kind == "box":
        return [Part("box", _T(yaw, (x, y, d["h"] / 2)), size=np.array([d["sx"], d["sy"], d["h"]]))]
    if kind == "pedestal":
        return [Part("cylinder", _T(0.0, (x, y, d["h"] / 2)), radius=d["radius"], length=d["h"])]
    top_t = 0.04
    leg = 0.05
    Tt = _T(yaw, (x, y, d["h"] - top_t / 2))
    parts = [Part("box", Tt, size=np.array([d["sx"], d["sy"], top_t]))]
    leg_h = d["h"] - top_t
    for sx in (-1, 1):
        for sy in (-1, 1):
            off = np.array([sx * (d["sx"] / 2 - leg), sy * (d["sy"] / 2 - leg), 0.0])
            c = Tt[:3, :3] @ off + np.array([x, y, leg_h / 2])
            parts.append(Part("box", _T(yaw, c), size=np.array([leg, leg, leg_h])))
    return parts


def _fence(rng, obstacle_radius: float, first_id: int) -> tuple[list[Obstacle], float, float]:
    """The four fence walls, far enough that a path 1-2 m outside the obstacles fits with a margin;
    returns them and the fence's half extents (hx, hy)."""
    path_radius = obstacle_radius + 1.5
    hx = path_radius + rng.uniform(0.7, 1.2)
    hy = path_radius + rng.uniform(0.7, 1.2)
    wall_h = rng.uniform(1.4, 2.2)
    th = 0.04
    walls = [("wall_south", (0.0, -hy - th / 2), (2 * hx, th)), ("wall_north", (0.0, hy + th / 2), (2 * hx, th)),
             ("wall_west", (-hx - th / 2, 0.0), (th, 2 * hy)), ("wall_east", (hx + th / 2, 0.0), (th, 2 * hy))]
    out = [Obstacle(first_id + i, name, "wall",
                    [Part("box", _T(0.0, (cx, cy, wall_h / 2)), size=np.array([sx, sy, wall_h]))])
           for i, (name, (cx, cy), (sx, sy)) in enumerate(walls)]
    return out, hx, hy


def scene_mesh(hx: float, hy: float, labelled_parts,
               floor_margin: float = 0.2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertices (v, 3), triangles (f, 3) and triangle labels (f,) of the floor quad (label 0, reaching
    `floor_margin` beyond the fence so no gap shows at the wall foot) and of (label, Part) pairs."""
    fx, fy = hx + floor_margin, hy + floor_margin
    verts = [np.array([[-fx, -fy, 0], [fx, -fy, 0], [fx, fy, 0], [-fx, fy, 0]], float)]
    tris = [np.array([[0, 1, 2], [0, 2, 3]], np.int32)]
    labels = [np.zeros(2, np.int32)]
    nv = 4
    for label, p in labelled_parts:
        v, f = part_mesh(p)
        verts.append(v)
        tris.append(f + nv)
        labels.append(np.full(len(f), label, np.int32))
        nv += len(v)
    return np.vstack(verts), np.vstack(tris), np.concatenate(labels)


def robot_in_cell(seed: int, x: float, y: float):
    """The robot arm standing at (x, y), its yaw and joints drawn from the seed."""
    from devices.simulator.robot_arm import RobotInCell, arm_parts, random_joints

    rng_robot = np.random.default_rng([seed, 707])
    T_wb = _T(rng_robot.uniform(-np.pi, np.pi), (x, y, 0.0))
    q = random_joints(rng_robot)
    return RobotInCell(T_wb, q, [Part.from_dict(d) for d in arm_parts(T_wb, q)])


def make_classic_scene(seed: int, n_obstacles: int | None = None, robot: bool = False) -> Scene:
    """A random cell of the classic family: a table, a pedestal and upright boxes near the origin, fence
    walls around, floor at z = 0; with `robot`, a robot arm among them (its own label, not an
    obstacle: the map must lose it). scenes.make_scene picks the family.

    The camera path (path.py) circles the obstacles at 1-3 m, inside the fence."""
    rng = np.random.default_rng([seed, 101])
    n = int(n_obstacles if n_obstacles is not None else rng.integers(4, 9))
    if not 4 <= n <= 8:
        from scanmap.errors import ScanmapError
        raise ScanmapError(f"obstacle count must be 4..8 in a classic scene (clutter: 3..15 groups), got {n}")
    specs = _obstacle_specs(rng, n, robot)
    placed = _place_footprints(rng, specs)
    obstacle_radius = max(np.hypot(x, y) + r for x, y, r in placed)

    arm = None
    if robot:
        (x, y, _) = placed.pop()
        specs.pop()
        arm = robot_in_cell(seed, x, y)
    obstacles = [Obstacle(i + 1, f"{k}_{i + 1}", k, _obstacle_parts(k, d, x, y, rng.uniform(-np.pi, np.pi)))
                 for i, ((k, d), (x, y, _)) in enumerate(zip(specs, placed))]
    walls, hx, hy = _fence(rng, obstacle_radius, len(obstacles) + 1)
    return assemble_scene(seed, obstacles + walls, (hx, hy), obstacle_radius, arm)


def assemble_scene(seed: int, obstacles: list[Obstacle], half_extent, obstacle_radius: float, arm=None,
                   family: str = "classic", fence: np.ndarray | None = None, floor_margin: float = 0.2) -> Scene:
    """The Scene of labelled obstacles (ids 1..n, walls included) and the robot arm (label n + 1):
    the mesh with the floor quad, the texture, the label names."""
    kinds = [o.kind for o in obstacles]
    names = {0: "floor", **{o.id: o.name for o in obstacles}}
    labelled = [(ob.id, p) for ob in obstacles for p in ob.parts]
    robot_label = -1
    if arm is not None:
        robot_label = len(obstacles) + 1
        names[robot_label] = "robot"
        kinds.append("box")
        labelled += [(robot_label, p) for p in arm.parts]
    hx, hy = half_extent
    verts, tris, labels = scene_mesh(hx, hy, labelled, floor_margin)
    texture = _make_texture(seed, len(kinds) + 1, kinds)
    return Scene(seed, verts, tris, labels, obstacles, (float(hx), float(hy)), float(obstacle_radius), texture,
                 names, arm, robot_label, family, fence)


# ---------------------------------------------------------------------------------------------- texture

def _make_texture(seed: int, n_labels: int, kinds: list[str]) -> Texture:
    rng = np.random.default_rng([seed, 202])
    base = rng.uniform(0.3, 0.7, n_labels)
    base[0] = rng.uniform(0.35, 0.5)      # concrete floor
    stripe_k = np.zeros((n_labels, 3))
    for lab in range(1, n_labels):
        kind = kinds[lab - 1]
        if kind == "wall" or rng.uniform() < 0.4:
            d = rng.normal(size=3)
            if kind == "wall":
                d = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(0.5, 2.0)])  # hazard tape
            d /= np.linalg.norm(d)
            stripe_k[lab] = d * 2 * np.pi / rng.uniform(0.08, 0.3)
    blob_scale = rng.uniform(0.12, 0.35, n_labels)
    speckle = rng.uniform(0.08, 0.2, n_labels)
    return Texture(seed, base, stripe_k, blob_scale, speckle)


def _hash01(ix: np.ndarray, iy: np.ndarray, iz: np.ndarray, salt: int) -> np.ndarray:
    """Deterministic pseudo-random value in [0,1) per integer lattice point (vectorised 32-bit hash)."""
    with np.errstate(over="ignore"):
        h = (ix.astype(np.uint32) * np.uint32(0x9E3779B1)) ^ (iy.astype(np.uint32) * np.uint32(0x85EBCA77)) \
            ^ (iz.astype(np.uint32) * np.uint32(0xC2B2AE3D)) ^ np.uint32(salt & 0xFFFFFFFF)
        h ^= h >> np.uint32(16)
        h *= np.uint32(0x7FEB352D)
        h ^= h >> np.uint32(15)
        h *= np.uint32(0x846CA68B)
        h ^= h >> np.uint32(16)
    return h.astype(np.float32) * np.float32(1.0 / 4294967296.0)


def value_noise(p: np.ndarray, scale: float | np.ndarray, salt: int) -> np.ndarray:
    """Smooth 3-D value noise in [0,1] with feature size `scale` metres. p (n,3) -> (n,) float32."""
    q = p / np.asarray(scale, float).reshape(-1, 1)
    q0 = np.floor(q)
    f = (q - q0).astype(np.float32)
    w = f * f * (3 - 2 * f)
    i0 = q0.astype(np.int64)
    x0, y0, z0 = i0[:, 0], i0[:, 1], i0[:, 2]
    x1, y1, z1 = x0 + 1, y0 + 1, z0 + 1
    wx, wy, wz = w[:, 0], w[:, 1], w[:, 2]
    # trilinear blend of the 8 lattice values
    c00 = _hash01(x0, y0, z0, salt) * (1 - wx) + _hash01(x1, y0, z0, salt) * wx
    c10 = _hash01(x0, y1, z0, salt) * (1 - wx) + _hash01(x1, y1, z0, salt) * wx
    c01 = _hash01(x0, y0, z1, salt) * (1 - wx) + _hash01(x1, y0, z1, salt) * wx
    c11 = _hash01(x0, y1, z1, salt) * (1 - wx) + _hash01(x1, y1, z1, salt) * wx
    return (c00 * (1 - wy) + c10 * wy) * (1 - wz) + (c01 * (1 - wy) + c11 * wy) * wz


def reflectivity(tex: Texture, p_world: np.ndarray, label: np.ndarray) -> np.ndarray:
    """Reflectivity in [0.05, 0.95] of surface points. p_world (n,3), label (n,) int -> (n,)."""
    p = np.asarray(p_world, float)
    lab = np.asarray(label, np.int64)
    base = tex.base[lab]
    salt = tex.seed * 7919
    # blobs: thresholded noise gives sharp-edged patches (labels, paint, dirt) - good SIFT corners
    blob = value_noise(p, tex.blob_scale[lab], salt + 1)
    blob = np.clip((blob - 0.5) * 6.0, -1, 1) * np.where(lab == FLOOR_LABEL, 0.12, 0.2)
    # mid-scale mottling and fine speckle
    mid = (value_noise(p, 0.06, salt + 2) - 0.5) * 0.25
    fine = (value_noise(p, 0.015, salt + 3) - 0.5) * tex.speckle[lab] * 2
    # stripes (fences' hazard tape, ribbed panels), broken up by the blobs so they stay distinctive
    k = tex.stripe_k[lab]
    has = np.any(k != 0, axis=1)
    phase = np.einsum("ij,ij->i", k, p)
    stripe = np.where(has, np.tanh(4 * np.sin(phase)) * 0.18, 0.0)
    return np.clip(base + blob + mid + fine + stripe, 0.05, 0.95).astype(np.float64)
