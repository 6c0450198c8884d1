"""Boxes whose faces lie on a grid fixed in the cell, for two sessions of it to give the same boxes.

A box face sits at its piece's extreme map point, and two sessions' maps of one cell differ by
millimetres (#20's pair: 4.3 mm median, 7.3 mm p90 in the reference frame), so their boxes do too,
even where the decomposition is the same. Grown outward to the next lines of a grid of pitch
[obstacles] snap_grid in the floor frame (which a reference tracker fixes in the cell: MapInput
T_world_anchor), with the yaw rounded to snap_yaw_deg, two boxes a few millimetres apart become the
same box unless a face crosses a grid line. Each snapped box holds the box it came from (conservative),
at up to one grid pitch more per axis.
"""
from __future__ import annotations

import numpy as np

from .boxes import Box, yaw_of, yaw_pose

_EPS = 1e-9   # a face already on a grid line stays there


def snap_box(box: Box, pitch: float, yaw_step: float) -> Box:
    """The gravity-aligned box with the yaw of `box` rounded to a multiple of yaw_step (rad; 0 = keep)
    whose faces are the grid lines (pitch, m; along the rounded yaw's axes, through the frame's
    origin) at or just outside box's corners. Oriented (tilted) boxes are returned as they are."""
    if abs(box.T[2, 2]) < 1 - 1e-9:
        return box
    yaw = yaw_of(box.T)
    if yaw_step > 0:
        yaw = round(yaw / yaw_step) * yaw_step
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s], [s, c]])
    corners = box.corners()
    q = np.c_[corners[:, :2] @ R, corners[:, 2]]            # corners in the rounded box axes
    lo = np.floor(q.min(axis=0) / pitch + _EPS) * pitch
    hi = np.ceil(q.max(axis=0) / pitch - _EPS) * pitch
    mid = 0.5 * (lo + hi)
    return Box(yaw_pose(yaw, np.r_[R @ mid[:2], mid[2]]), hi - lo, box.kind, box.members)
