"""The box a stage works on (floor frame, before it becomes a scene box) and the one yaw helper."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from scanmap.geometry import make_T

# wall: a large vertical plane; yaw: gravity-aligned with a yaw; oriented: free rotation where much
# smaller; small: a piece too small to stand alone (still an observed surface); cover: made for
# occupied cells no other box held
Kind = Literal["wall", "yaw", "oriented", "small", "cover"]


def yaw_pose(yaw: float, centre: np.ndarray) -> np.ndarray:
    """(4, 4) pose turned by `yaw` (rad) about z, at `centre` (3,)."""
    c, s = np.cos(yaw), np.sin(yaw)
    return make_T(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]), centre)


def yaw_of(T: np.ndarray) -> float:
    """Yaw (rad) of a gravity-aligned pose (4, 4)."""
    return float(np.arctan2(T[1, 0], T[0, 0]))


@dataclass
class Box:
    """A box in the floor frame (z up from the floor): pose T_floor_box (4, 4), full size (3,), its
    kind and the indices of the map points it was made for (members (m,) int)."""
    T: np.ndarray
    size: np.ndarray
    kind: Kind
    members: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))

    @property
    def z_range(self) -> tuple[float, float]:
        h = 0.5 * float(abs(self.T[2, :3]) @ self.size)
        return self.T[2, 3] - h, self.T[2, 3] + h

    @property
    def volume(self) -> float:
        return float(np.prod(self.size))

    def set_z_range(self, lo: float, hi: float) -> None:
        """Extend or cut a gravity-aligned box to span heights lo..hi."""
        self.T[2, 3], self.size[2] = 0.5 * (lo + hi), hi - lo

    def corners(self) -> np.ndarray:
        """(8, 3) corners in the floor frame."""
        s = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float)
        return (s * self.size / 2) @ self.T[:3, :3].T + self.T[:3, 3]

    def corners_xy(self) -> np.ndarray:
        """(4, 2) footprint corners of a gravity-aligned box."""
        local = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * (0.5 * self.size[:2])
        return local @ self.T[:2, :2].T + self.T[:2, 3]

    def footprint_holds(self, xy: np.ndarray, tol: float) -> bool:
        """Whether the point xy (2,) lies in the box's footprint grown by tol."""
        q = self.T[:2, :2].T @ (xy - self.T[:2, 3])
        return bool(np.all(np.abs(q) <= 0.5 * self.size[:2] + tol))

    def contains(self, p: np.ndarray, tol: float = 0.0) -> np.ndarray:
        """(n,) bool: points p (n, 3) (floor frame) inside the box grown by tol."""
        q = (p - self.T[:3, 3]) @ self.T[:3, :3]
        return np.all(np.abs(q) <= 0.5 * self.size + tol, axis=1)


def rect(p_F: np.ndarray, yaw: float) -> tuple[np.ndarray, float, np.ndarray]:
    """Tightest box with heading `yaw` around points (n, 3): (centre (3,), yaw, size (3,))."""
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s], [s, c]])
    uv = p_F[:, :2] @ R
    lo = np.concatenate([uv.min(axis=0), [p_F[:, 2].min()]])
    hi = np.concatenate([uv.max(axis=0), [p_F[:, 2].max()]])
    mid = 0.5 * (lo + hi)
    return np.concatenate([R @ mid[:2], [mid[2]]]), yaw, hi - lo


def hull_box(a: Box, b: Box, yaw: float, kind: Kind = "yaw") -> Box:
    """The gravity-aligned box with heading `yaw` that holds both boxes (all their corners)."""
    centre, yaw, size = rect(np.vstack([a.corners(), b.corners()]), yaw)
    return Box(yaw_pose(yaw, centre), size, kind, np.concatenate([a.members, b.members]))
