"""Sample stations for a hand-eye robot program: tool poses in a spherical volume element about a centre.

The tool's z axis points at the sphere's centre (the inward normal), then it is tilted and rolled at
random; rotation ranges are large against the translation ranges because the rotation part of hand-eye
is what conditions the problem (Tsai-Lenz; Shah).
"""
from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from scanmap import geometry as g
from scanmap.errors import ScanmapError


def generate_stations(n: int, center=(0.0, 0.0, 0.0), radius=(0.55, 0.7), azimuth_deg=(-45.0, 45.0),
                      elevation_deg=(20.0, 60.0), tilt_deg=25.0, roll_deg=90.0, seed: int = 0) -> np.ndarray:
    """Tool poses in the robot base frame.

    n: number of stations; center (3,) the sphere's centre in the base frame (m); radius, azimuth_deg,
    elevation_deg: (min, max) ranges of the spherical element (azimuth about base z from +x, elevation
    from the xy plane); tilt_deg: largest tilt of the tool z axis away from the inward normal; roll_deg:
    largest roll about it. Returns T_base_tool (n,4,4)."""
    for name, (lo, hi) in (("radius", radius), ("azimuth_deg", azimuth_deg), ("elevation_deg", elevation_deg)):
        if not (np.isfinite(lo) and np.isfinite(hi) and lo <= hi):
            raise ScanmapError(f"stations: bad {name} range ({lo}, {hi})")
    if radius[0] <= 0:
        raise ScanmapError(f"stations: radius must be > 0, got {radius[0]}")
    if n < 1:
        raise ScanmapError(f"stations: need n >= 1, got {n}")
    rng = np.random.default_rng(seed)
    # stratify azimuth so the stations spread over the element rather than clump
    u = (np.arange(n) + rng.uniform(0, 1, n)) / n
    az = np.radians(azimuth_deg[0] + (azimuth_deg[1] - azimuth_deg[0]) * rng.permutation(u))
    # uniform on the sphere's surface in elevation: sample sin(elevation)
    s0, s1 = math.sin(math.radians(elevation_deg[0])), math.sin(math.radians(elevation_deg[1]))
    el = np.arcsin(rng.uniform(s0, s1, n))
    r = rng.uniform(radius[0], radius[1], n)
    d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)
    p = np.asarray(center, float) + r[:, None] * d
    z = -d                                             # tool z looks at the centre
    ref = np.where(np.abs(z[:, 2:3]) > 0.95, [[1.0, 0, 0]], [[0, 0, 1.0]])
    x = np.cross(ref, z)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(z, x)
    R0 = np.stack([x, y, z], axis=2)
    # tilt about a random in-plane axis, then roll about the tool z
    phi = rng.uniform(0, 2 * math.pi, n)
    tilt = np.radians(tilt_deg) * np.sqrt(rng.uniform(0, 1, n))
    axis = np.stack([np.cos(phi), np.sin(phi), np.zeros(n)], axis=1)
    R_tilt = Rotation.from_rotvec(axis * tilt[:, None]).as_matrix()
    R_roll = Rotation.from_rotvec(np.stack([np.zeros(n), np.zeros(n),
                                            np.radians(rng.uniform(-roll_deg, roll_deg, n))], axis=1)).as_matrix()
    R = R0 @ R_tilt @ R_roll
    return g.make_T(R, p)


def format_stations_csv(T_base_tool: np.ndarray) -> str:
    """CSV for a robot program: ``station,tx,ty,tz,qx,qy,qz,qw`` plus ZYX Euler angles in degrees
    (``rz_deg,ry_deg,rx_deg``, the A B C of KUKA-style controllers)."""
    t, q = g.pose7_from_T(T_base_tool)
    eul = Rotation.from_matrix(T_base_tool[:, :3, :3]).as_euler("ZYX", degrees=True)
    lines = ["station,tx,ty,tz,qx,qy,qz,qw,rz_deg,ry_deg,rx_deg"]
    for i in range(len(t)):
        lines.append(",".join([str(i)] + [f"{v:.6f}" for v in (*t[i], *q[i], *eul[i])]))
    return "\n".join(lines) + "\n"
