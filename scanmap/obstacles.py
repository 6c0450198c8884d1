"""The planning scene: obstacles as primitives, shared by reconstruction, probing and the exporters.

Sizes are full edge lengths in metres (exporters that want half-sizes halve them). Poses are
``T_world_x (4, 4)`` in the scene's frame (the map, or the robot cell after calibration).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from scanmap.errors import ScanmapError


def _T(value) -> np.ndarray:
    return np.asarray(value, dtype=float).reshape(4, 4)


@dataclass
class Box:
    name: str
    T_world_box: np.ndarray
    size: np.ndarray  # (3,) full edge lengths along the box's x, y, z

    def __post_init__(self) -> None:
        self.T_world_box = _T(self.T_world_box)
        self.size = np.asarray(self.size, dtype=float).reshape(3)

    @property
    def center(self) -> np.ndarray:
        return self.T_world_box[:3, 3]

    @property
    def volume(self) -> float:
        return float(np.prod(self.size))

    def corners(self) -> np.ndarray:
        """The eight corners ``(8, 3)`` in the world frame."""
        s = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float)
        return (s * self.size / 2) @ self.T_world_box[:3, :3].T + self.center

    def contains(self, p_world: np.ndarray, tolerance: float = 0.0) -> np.ndarray:
        """Whether points ``(n, 3)`` lie inside the box grown by ``tolerance`` on every side; ``(n,) bool``."""
        p_box = (np.asarray(p_world, dtype=float) - self.center) @ self.T_world_box[:3, :3]
        return np.all(np.abs(p_box) <= self.size / 2 + tolerance, axis=1)

    def to_dict(self) -> dict:
        return {"name": self.name, "T_world_box": self.T_world_box.tolist(), "size": self.size.tolist()}


@dataclass
class Plane:
    name: str
    normal: np.ndarray  # (3,) unit, pointing to the free side (up for a floor)
    offset: float       # points x with normal . x + offset = 0

    def __post_init__(self) -> None:
        n = np.asarray(self.normal, dtype=float).reshape(3)
        norm = np.linalg.norm(n)
        if not np.isfinite(norm) or norm < 1e-9:
            raise ScanmapError(f"plane {self.name!r} has a degenerate normal {n.tolist()}")
        self.normal, self.offset = n / norm, float(self.offset) / norm

    def to_dict(self) -> dict:
        return {"name": self.name, "normal": self.normal.tolist(), "offset": self.offset}


@dataclass
class Cylinder:
    name: str
    T_world_cyl: np.ndarray  # axis along the local z, centred
    radius: float
    length: float

    def __post_init__(self) -> None:
        self.T_world_cyl = _T(self.T_world_cyl)
        self.radius, self.length = float(self.radius), float(self.length)

    def to_dict(self) -> dict:
        return {"name": self.name, "T_world_cyl": self.T_world_cyl.tolist(), "radius": self.radius, "length": self.length}


@dataclass
class Sphere:
    name: str
    center: np.ndarray
    radius: float

    def __post_init__(self) -> None:
        self.center = np.asarray(self.center, dtype=float).reshape(3)
        self.radius = float(self.radius)

    def to_dict(self) -> dict:
        return {"name": self.name, "center": self.center.tolist(), "radius": self.radius}


@dataclass
class ObstacleScene:
    boxes: list[Box] = field(default_factory=list)
    planes: list[Plane] = field(default_factory=list)
    cylinders: list[Cylinder] = field(default_factory=list)
    spheres: list[Sphere] = field(default_factory=list)
    frame: str = "map"

    def to_dict(self) -> dict:
        """The content of ``obstacles.json``."""
        return {
            "format": "scanmap-obstacles", "version": 1, "frame": self.frame, "units": "m",
            "boxes": [b.to_dict() for b in self.boxes], "planes": [p.to_dict() for p in self.planes],
            "cylinders": [c.to_dict() for c in self.cylinders], "spheres": [s.to_dict() for s in self.spheres],
        }

    @classmethod
    def from_dict(cls, d: dict) -> "ObstacleScene":
        try:
            scene = cls(
                boxes=[Box(b["name"], b["T_world_box"], b["size"]) for b in d.get("boxes", [])],
                planes=[Plane(p["name"], p["normal"], p["offset"]) for p in d.get("planes", [])],
                cylinders=[Cylinder(c["name"], c["T_world_cyl"], c["radius"], c["length"]) for c in d.get("cylinders", [])],
                spheres=[Sphere(s["name"], s["center"], s["radius"]) for s in d.get("spheres", [])],
                frame=str(d.get("frame", "map")),
            )
        except (KeyError, TypeError, ValueError, AttributeError, OverflowError) as exc:
            raise ScanmapError(f"obstacles: bad or missing field {str(exc)[:80]}") from None
        return scene.checked()

    def checked(self, what: str = "obstacles") -> "ObstacleScene":
        """This scene if every pose and size is finite and within MAX_COORD_M and no size is negative
        (a scene read from a file); else ScanmapError naming the primitive."""
        from scanmap.safeio import MAX_COORD_M

        prims = [(b.name, b.T_world_box, b.size) for b in self.boxes]
        prims += [(c.name, c.T_world_cyl, [c.radius, c.length]) for c in self.cylinders]
        prims += [(s.name, s.center, [s.radius]) for s in self.spheres]
        prims += [(p.name, [p.offset], []) for p in self.planes]
        for name, at, dims in prims:
            v = np.r_[np.ravel(at), np.ravel(dims)]
            if not (np.all(np.isfinite(v)) and np.abs(v).max() <= MAX_COORD_M and np.all(np.asarray(dims) >= 0)):
                raise ScanmapError(f"{what}: {str(name)[:40]!r} has a position or size that is not finite, "
                                   f"negative or beyond {MAX_COORD_M:g} m")
        return self

    def merged(self, other: "ObstacleScene") -> "ObstacleScene":
        """This scene and ``other`` in one (same frame required)."""
        if other.frame != self.frame:
            raise ScanmapError(f"cannot merge obstacles in frame {other.frame!r} into frame {self.frame!r}")
        return ObstacleScene(self.boxes + other.boxes, self.planes + other.planes,
                             self.cylinders + other.cylinders, self.spheres + other.spheres, self.frame)


def transform_scene(scene: ObstacleScene, T_new_old: np.ndarray, frame: str) -> ObstacleScene:
    """The scene in another frame: every pose premultiplied by T_new_old (4, 4), planes moved with it."""
    T = _T(T_new_old)
    R, t = T[:3, :3], T[:3, 3]
    planes = []
    for p in scene.planes:
        n = R @ p.normal
        planes.append(Plane(p.name, n, p.offset - float(n @ t)))
    return ObstacleScene(
        boxes=[Box(b.name, T @ b.T_world_box, b.size.copy()) for b in scene.boxes], planes=planes,
        cylinders=[Cylinder(c.name, T @ c.T_world_cyl, c.radius, c.length) for c in scene.cylinders],
        spheres=[Sphere(s.name, R @ s.center + t, s.radius) for s in scene.spheres], frame=frame)


def _check_T(T: np.ndarray, what: str) -> None:
    R = T[:3, :3]
    if not np.all(np.isfinite(T)) or not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise ScanmapError(f"{what} has a pose that is not a finite rigid transform")


def validate_scene(scene: ObstacleScene) -> None:
    """Raise :class:`ScanmapError` for anything a planner would choke on: zero, negative or non-finite
    sizes, broken poses, duplicate names."""
    names: set[str] = set()
    for kind, items in (("box", scene.boxes), ("plane", scene.planes), ("cylinder", scene.cylinders), ("sphere", scene.spheres)):
        for o in items:
            if o.name in names:
                raise ScanmapError(f"obstacle name {o.name!r} is used twice")
            names.add(o.name)
            what = f"{kind} {o.name!r}"
            if kind == "box":
                if not np.all(np.isfinite(o.size)) or np.any(o.size <= 0):
                    raise ScanmapError(f"{what} has size {o.size.tolist()}; sizes must be finite and positive")
                _check_T(o.T_world_box, what)
            elif kind == "cylinder":
                if not (np.isfinite(o.radius) and np.isfinite(o.length) and o.radius > 0 and o.length > 0):
                    raise ScanmapError(f"{what} has radius {o.radius} and length {o.length}; both must be positive")
                _check_T(o.T_world_cyl, what)
            elif kind == "sphere":
                if not (np.isfinite(o.radius) and o.radius > 0 and np.all(np.isfinite(o.center))):
                    raise ScanmapError(f"{what} has radius {o.radius}; it must be positive")
            elif not np.isfinite(o.offset):
                raise ScanmapError(f"{what} has offset {o.offset}")
