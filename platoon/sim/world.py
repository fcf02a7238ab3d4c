"""The world: every robot in a pymunk space, driven by wheel commands (pure; no bus, no clock).

Poses advance by the exact solution of Eq. 4 over each physics substep (no lateral slip), with
optional disturbances: first-order wheel-speed lag, a wheel-radius error and slip.  pymunk holds
a circle per robot and reports overlaps, published by the world node as collision events.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import pymunk

from platoon.config import Config
from platoon.problem.chain import robot_names
from platoon.problem.model import exact_pose
from platoon.problem.obstacles import Obstacle

__all__ = ["World", "clip_command"]

#: [m] beyond touching that a robot must be from everything for the step to skip pymunk's queries
_CLEAR = 1e-3


def _static_shape(body: pymunk.Body, ob: Obstacle, index: int) -> pymunk.Shape:
    """``ob`` as a sensor shape on the space's static body, tagged with its party index."""
    shape: pymunk.Shape
    if ob.is_circle:
        shape = pymunk.Circle(body, ob.radius, (ob.x, ob.y))
    else:
        shape = pymunk.Poly(body, ob.corners())
    shape.sensor = True
    shape.robot = index  # type: ignore[attr-defined]
    return shape


def _each(value: float | Sequence[float], n: int) -> list[float]:
    """One value per robot: ``value`` for all, or its own ``n`` values."""
    if isinstance(value, (int, float)):
        return [float(value)] * n
    out = [float(v) for v in value]
    if len(out) != n:
        raise ValueError(f"expected one value per robot ({n}), got {len(out)}")
    return out


def clip_command(wheels: tuple[float, float], limit: float) -> tuple[float, float]:
    """Wheel speeds (omega_L, omega_R) [rad/s] within the robot's physical limit ``limit``.

    A speed beyond the limit by more than 1e-9 rad/s is clipped to it (answers that sit on the
    bound are not clipped, so they are not counted as saturated); the same pair otherwise.
    """
    if all(abs(w) <= limit + 1e-9 for w in wheels):
        return wheels
    return (min(max(wheels[0], -limit), limit), min(max(wheels[1], -limit), limit))


class World:
    """Robots' true state.

    Parameters
    ----------
    names : list of str
    poses : array (n, 3)
        Start poses.
    r, l : float or sequence of float
        Nominal wheel radius and track [m], one for all robots or one per robot.
    robot_radius : float or sequence of float
        Collision radius [m], likewise.
    lag : float
        Wheel-speed lag time constant [s] (0: wheels follow commands at once).
    radius_error : float or sequence of float
        True wheel radius is ``r * (1 + radius_error)``, likewise.
    slip : float or sequence of float
        Fraction of wheel speed lost to slip, likewise.
    obstacles : sequence of Obstacle
        Static obstacles; a robot touching one is a collision with ``obstacle<i>`` (its index).
    """

    def __init__(
        self,
        names,
        poses,
        *,
        r: float | Sequence[float],
        l: float | Sequence[float],
        robot_radius: float | Sequence[float] = 0.035,
        lag: float = 0.0,
        radius_error: float | Sequence[float] = 0.0,
        slip: float | Sequence[float] = 0.0,
        obstacles: Sequence[Obstacle] = (),
    ) -> None:
        self.names = list(names)
        n = len(self.names)
        self.poses = np.array(poses, dtype=float)
        self.wheels = np.zeros((n, 2))
        rs, errs, slips = _each(r, n), _each(radius_error, n), _each(slip, n)
        self.r_true = [rs[i] * (1.0 + errs[i]) * (1.0 - slips[i]) for i in range(n)]
        self.l = _each(l, n)
        self.lag = lag
        self.space = pymunk.Space()
        self.bodies, self.shapes = [], []
        self._radii = _each(robot_radius, n)
        for i, (pose, radius) in enumerate(zip(self.poses, self._radii)):
            body = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
            body.position = (float(pose[0]), float(pose[1]))
            body.angle = float(pose[2])
            shape = pymunk.Circle(body, radius)
            shape.sensor = True
            shape.robot = i
            self.space.add(body, shape)
            self.bodies.append(body)
            self.shapes.append(shape)
        #: the obstacles' bounding boxes (left, bottom, right, top) [m], as pymunk's queries see them
        self._boxes: list[tuple[float, float, float, float]] = []
        for j, ob in enumerate(obstacles):
            fixed = _static_shape(self.space.static_body, ob, len(self.names) + j)
            self.space.add(fixed)
            bb = fixed.cache_bb()
            self._boxes.append((bb.left, bb.bottom, bb.right, bb.top))
        #: who a touch is with: the robots, then the obstacles by index
        self.parties = self.names + [f"obstacle{j}" for j in range(len(obstacles))]
        self._touching: set[tuple[int, int]] = set()

    def _near(self, poses: Sequence[Sequence[float]]) -> bool:
        """Whether a robot may touch another or an obstacle: within ``_CLEAR`` of touching it.

        Where none is, pymunk's queries would find nothing (two circles touch closer than their
        radii; a query finds no shape whose bounding box its own does not meet), and are skipped:
        most steps of a platoon that keeps its distances.
        """
        radii = self._radii
        for (x, y, _), r in zip(poses, radii):
            m = r + _CLEAR
            for left, bottom, right, top in self._boxes:
                if left - m <= x <= right + m and bottom - m <= y <= top + m:
                    return True
        # Robot pairs, swept along x: only those within reach in x are measured.
        order = sorted(range(len(poses)), key=lambda i: poses[i][0])
        reach = 2 * max(radii, default=0.0) + _CLEAR
        for a, i in enumerate(order):
            xi, yi = poses[i][0], poses[i][1]
            for j in order[a + 1 :]:
                dx = poses[j][0] - xi
                if dx > reach:
                    break
                if math.hypot(dx, poses[j][1] - yi) <= radii[i] + radii[j] + _CLEAR:
                    return True
        return False

    @classmethod
    def from_config(cls, cfg: Config) -> World:
        """The world a run's config describes: every robot at its start pose."""
        names = robot_names(cfg.platoon.followers)
        poses, _ = cfg.layout()
        each = [cfg.for_robot(n) for n in names]
        return cls(
            names,
            poses,
            r=[c.robot.r for c in each],
            l=[c.robot.l for c in each],
            robot_radius=[c.world.robot_radius for c in each],
            lag=cfg.world.lag,
            radius_error=[c.world.radius_error for c in each],
            slip=[c.world.slip for c in each],
            obstacles=cfg.world.obstacles,
        )

    def advance(self, commands: np.ndarray, dt: float) -> list[tuple[str, str]]:
        """Move every robot over ``dt`` [s] under ``commands`` (n, 2) [rad/s].

        Returns the pairs (of robots, or a robot and an obstacle) that started touching during
        this step.
        """
        if self.lag > 0:
            a = 1.0 - math.exp(-dt / self.lag)
            self.wheels += a * (np.asarray(commands) - self.wheels)
        else:
            self.wheels = np.array(commands, dtype=float)
        # On Python floats (exact_step's arithmetic, without an array a robot): the same poses.
        poses = [
            exact_pose(x, y, th, wl, wr, dt, rt, lt)
            for (x, y, th), (wl, wr), rt, lt in zip(
                self.poses.tolist(), self.wheels.tolist(), self.r_true, self.l
            )
        ]
        self.poses[:] = poses
        touching = set()
        if self._near(poses):
            # pymunk's bodies are only read by these queries: moved to the poses when asked.
            for (x, y, th), body in zip(poses, self.bodies):
                body.position = (x, y)
                body.angle = th
                self.space.reindex_shapes_for_body(body)
            for shape in self.shapes:
                for hit in self.space.shape_query(shape):
                    j = hit.shape.robot
                    if j != shape.robot:
                        touching.add((min(j, shape.robot), max(j, shape.robot)))
        new = sorted(touching - self._touching)
        self._touching = touching
        return [(self.parties[i], self.parties[j]) for i, j in new]
