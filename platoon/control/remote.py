"""A follower driven from outside the platoon: ``controller.kind = "ros2"`` (a ROS 2 node's Twist).

:class:`RosDriven` turns the velocity a ROS 2 controller sends on ``/<robot>/cmd_vel``
(``geometry_msgs/Twist``: ``linear.x`` [m/s], ``angular.z`` [rad/s]) into the robot's wheel speeds
(by its own ``r`` and ``l``), clipped to its wheel limits.  The Twist comes from a *source* the
controller node attaches (:attr:`RosDriven.source`: the ROS side lives in the node, this class
knows nothing of Zenoh); without one (replay, the one-process engine) it cannot decide.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from platoon.control.observation import Observation
from platoon.control.protocol import Decision
from platoon.errors import ControllerError
from platoon.problem.model import wheel_speeds

__all__ = ["RosDriven"]


class RosDriven:
    """The follower ``robot`` commanded by a ROS 2 node (see the module docstring).

    Parameters
    ----------
    cfg : Config
        The robot's own config (its wheels, limits, spacing policy).
    robot : str
    rng : numpy.random.Generator
        Unused (a Twist is what it is).
    """

    #: it steers by what ROS says, not by the radio's plans
    uses_plans = False

    def __init__(self, cfg: Any, robot: str, rng: np.random.Generator) -> None:
        self.robot = robot
        self.r, self.l = cfg.robot.r, cfg.robot.l
        self.lo, self.hi = cfg.mpc.omega_min, cfg.mpc.omega_max
        self.params = cfg.mpc_params()
        self.omega_prev = (0.0, 0.0)
        #: ``source(t, tick)`` -> (v [m/s], w [rad/s]): the tick's Twist, attached by the node
        self.source: Callable[[float, int], tuple[float, float]] | None = None

    def decide(self, obs: Observation) -> Decision:
        """The wheel speeds of the Twist the source gives for this tick, clipped."""
        if self.source is None:
            raise ControllerError(
                f'{self.robot}: controller.kind = "ros2" is driven from ROS 2 (platoon run --ros2), '
                "and nothing connects it here",
                robot=self.robot,
                tick=obs.tick,
            )
        v, w = self.source(obs.t, obs.tick)
        left, right = wheel_speeds(self.r, self.l, v, w)
        omega = (min(self.hi, max(self.lo, left)), min(self.hi, max(self.lo, right)))
        d_des = self.params.desired_distance(self.omega_prev)
        self.omega_prev = omega
        return Decision(omega, d_des, {"twist": [v, w], "clipped": omega != (left, right)})
