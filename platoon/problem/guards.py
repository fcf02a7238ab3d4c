"""Safety against every robot and obstacle in reach (``mpc.avoid = "all"``): Eq. 13's rows for each.

Pure geometry.  Eq. 13 keeps the follower on its side of a line d_safe short of its predecessor
(held where it was last seen).  With ``mpc.avoid = "all"`` every other robot it sees, held where
it was last seen, gets the same row, and every obstacle the row of the tangent to the obstacle
grown by the robot's radius and the margin at the point nearest the robot: ``e . (p(k+1) - p(t))
<= rhs`` for each prediction step k, with e the unit vector from the robot towards it.  For a
convex obstacle the half-plane holds all of the grown obstacle on its far side, so meeting it
keeps the robot's body off the obstacle (docs/design.md, "Safety against everything in reach").
A row the robot cannot reach within the horizon is left out (it cannot bind).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import numpy as np

from platoon.problem.obstacles import Obstacle, nearest_point
from platoon.problem.params import MPCParams

__all__ = ["guard_rows", "reach"]


def reach(params: MPCParams) -> float:
    """The farthest [m] the robot can move over its horizon at its wheel limits."""
    fastest = max(abs(params.omega_min), abs(params.omega_max))
    return params.horizon * params.Ts * params.r * fastest


def guard_rows(
    params: MPCParams,
    pose: np.ndarray,
    others: Iterable[tuple[float, float]],
    obstacles: Sequence[Obstacle],
    body: float,
) -> np.ndarray:
    """Rows ``(k, e_x, e_y, rhs)`` in the moving frame of ``pose`` (x, y, theta) [m, rad].

    ``others`` are the positions [m] of the robots guarded against (world frame, held), each
    kept ``d_safe + margin`` away as the predecessor is; ``obstacles`` are kept ``body +
    margin`` [m] away (``body`` the robot's collision radius).  Rows out of reach are left out.
    """
    x, y, th = float(pose[0]), float(pose[1]), float(pose[2])
    c, s = math.cos(th), math.sin(th)
    far = reach(params)
    rows: list[list[float]] = []

    def add(ex: float, ey: float, rhs: float) -> None:
        if rhs < far:
            lx, ly = c * ex + s * ey, -s * ex + c * ey  # the world direction in the moving frame
            rows.extend([float(k), lx, ly, rhs] for k in range(params.horizon))

    for ox, oy in others:
        d = math.hypot(ox - x, oy - y)
        if d > 1e-9:
            add((ox - x) / d, (oy - y) / d, d - params.safe_distance)
    for ob in obstacles:
        if ob.is_circle:
            d = math.hypot(ob.x - x, ob.y - y)
            if d > 1e-9:
                add((ob.x - x) / d, (ob.y - y) / d, d - ob.radius - body - params.margin)
            continue
        nx, ny = nearest_point(ob, x, y)
        d = math.hypot(nx - x, ny - y)
        if d > 1e-9:  # (a centre inside the box has no tangent: the world counts the collision)
            add((nx - x) / d, (ny - y) / d, d - body - params.margin)
    return np.array(rows).reshape(-1, 4)
