"""A robot arm standing in the simulated cell: the small four-joint arm shipped as
scanmap/data/arm4.urdf, posed by forward kinematics (yourdfpy), as box and cylinder parts.

The truth of such a cell carries the arm's base pose (as the calibration T_base_vr, the tracking
frame being the simulator's world) and its joint angles, so the arm's removal from its own map is
tested against the surfaces it really had."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ARM_URDF = Path(__file__).resolve().parents[2] / "scanmap" / "data" / "arm4.urdf"
REACH_RADIUS = 0.75          # the posed arm's footprint stays within this of its base (m)


@dataclass
class RobotInCell:
    T_world_base: np.ndarray                 # (4, 4)
    joints: dict[str, float]
    parts: list = field(default_factory=list)   # scene.Part, world frame (the caller makes them)
    urdf: str = str(ARM_URDF)

    def joints_csv(self) -> str:
        return ",".join(self.joints) + "\n" + ",".join(f"{v:.6f}" for v in self.joints.values()) + "\n"


def random_joints(rng) -> dict[str, float]:
    """A pose reaching out and up (the forearm above the floor, inside REACH_RADIUS)."""
    return {"j1": float(rng.uniform(-np.pi, np.pi)), "j2": float(rng.uniform(-0.7, 0.7)),
            "j3": float(rng.uniform(0.3, 1.1)), "j4": float(rng.uniform(-np.pi, np.pi))}


def arm_parts(T_world_base: np.ndarray, joints: dict[str, float]) -> list[dict]:
    """The arm's links as primitives in the world frame, in scene.Part's dict form (type box with
    size, or cylinder along its local z with radius and length; T_world_part)."""
    import yourdfpy

    robot = yourdfpy.URDF.load(str(ARM_URDF))
    robot.update_cfg({k: np.float64(v) for k, v in joints.items()})
    parts = []
    for name, link in robot.link_map.items():
        T_world_link = T_world_base @ robot.get_transform(name, robot.base_link)
        for c in link.collisions:
            T = T_world_link @ (np.eye(4) if c.origin is None else c.origin)
            g = c.geometry
            if g.box is not None:
                parts.append({"type": "box", "T_world_part": T.tolist(), "size": np.asarray(g.box.size, float).tolist()})
            elif g.cylinder is not None:
                parts.append({"type": "cylinder", "T_world_part": T.tolist(), "radius": float(g.cylinder.radius),
                              "length": float(g.cylinder.length)})
    return parts
