"""Obstacle scenes shared by the export tests (a table with a leg, a tilted box, a floor plane)."""
import numpy as np
from scipy.spatial.transform import Rotation

from scanmap.obstacles import Box, ObstacleScene, Plane


def pose(rpy, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", rpy).as_matrix()
    T[:3, 3] = t
    return T


def table_scene() -> ObstacleScene:
    return ObstacleScene(
        boxes=[
            Box("table_top", pose([0, 0, 0.3], [1.0, 0.5, 0.74]), np.array([1.2, 0.8, 0.04])),
            Box("leg 1", pose([0, 0, 0.3], [0.5, 0.2, 0.36]), np.array([0.05, 0.05, 0.72])),
            Box("tilted", pose([0.2, -0.4, 1.0], [-1.0, 2.0, 0.5]), np.array([0.3, 0.2, 0.1])),
        ],
        planes=[Plane("floor", np.array([0.0, 0.0, 1.0]), 0.01)],
        cylinders=[], spheres=[],
    )
