"""The predecessor's trail: where it has been, and the point a given arc length behind it.

Pure geometry.  ``platoon.reference = "trail"`` puts the follower's reference on the path its
predecessor drove (the positions it observed of it) instead of straight behind the
predecessor's current position, so on a curve it follows the curve instead of cutting it
(docs/design.md, "Trail following").
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["Trail"]

#: Least distance [m] between two kept trail points: finer than the camera's noise would only
#: keep the noise (its sigma is 1 mm by default, the leader's frames averaged over 0.1 s).
STEP = 0.004
#: Arc length [m] over which the trail's heading at a point is taken (either side of it).
HEADING_SPAN = 0.01


class Trail:
    """Positions of one robot, oldest first, kept ``STEP`` apart and up to ``keep`` [m] of arc.

    Parameters
    ----------
    keep : float
        Arc length [m] of trail kept behind the newest point.
    """

    def __init__(self, keep: float) -> None:
        self.keep = keep
        self.points: list[tuple[float, float]] = []

    def clear(self) -> None:
        """Forget every position."""
        self.points.clear()

    def push(self, x: float, y: float) -> None:
        """Add a position [m] if it is ``STEP`` from the newest; drop what is beyond ``keep``."""
        if self.points:
            lx, ly = self.points[-1]
            if math.hypot(x - lx, y - ly) < STEP:
                return
        self.points.append((x, y))
        arc = 0.0
        for i in range(len(self.points) - 1, 0, -1):
            (ax, ay), (bx, by) = self.points[i - 1], self.points[i]
            arc += math.hypot(bx - ax, by - ay)
            if arc > self.keep:
                del self.points[: i - 1]
                break

    def behind(self, d: float, head: tuple[float, float]) -> np.ndarray | None:
        """The point (x, y, heading) [m, m, rad] at arc length ``d`` behind ``head`` along the trail.

        ``head`` is the robot's latest position (the arc starts there, through the trail's
        points newest first); the heading is the direction of travel over ``HEADING_SPAN``
        either side of the point.  None while the trail is shorter than ``d``.
        """
        pts = [head, *reversed(self.points)]
        at = _along(pts, d)
        if at is None:
            return None
        near = _along(pts, max(d - HEADING_SPAN, 0.0))
        far = _along(pts, d + HEADING_SPAN) or pts[-1]
        assert near is not None  # d - span <= d, which is on the trail
        if math.hypot(near[0] - far[0], near[1] - far[1]) < 1e-9:
            near, far = pts[0], pts[-1]
        return np.array([at[0], at[1], math.atan2(near[1] - far[1], near[0] - far[0])])


def _along(pts: list[tuple[float, float]], d: float) -> tuple[float, float] | None:
    """The point at arc length ``d`` [m] along the polyline ``pts`` (None beyond its end)."""
    arc = 0.0
    for (bx, by), (ax, ay) in zip(pts, pts[1:]):
        seg = math.hypot(bx - ax, by - ay)
        if seg > 0 and arc + seg >= d:
            s = (d - arc) / seg
            return bx + s * (ax - bx), by + s * (ay - by)
        arc += seg
    return pts[0] if d <= 0 else None
