"""The follower-controller interface: what any controller of a follower is given and returns.

A controller is a plain class, built once per follower and run::

    class MyController:
        def __init__(self, cfg: Config, robot: str, rng: numpy.random.Generator) -> None: ...
        def decide(self, obs: Observation) -> Decision: ...

``cfg`` is the run's :class:`platoon.config.Config`, ``robot`` the follower it drives (``"f2"``),
``rng`` a generator seeded from the run's seed and the robot, so a controller that draws random
numbers replays too.  Every tick the controller node (or ``platoon demo``, ``replay``, ``sweep``)
calls :meth:`FollowerPolicy.decide` once with an :class:`Observation` and sends the
:class:`Decision`'s command.  Nothing else is required; a controller may also have:

* ``warm_up()``: called once before the first tick (build caches there, not in tick 1);
* ``record_command(t, omega)``: told that the command sent at ``t`` was ``omega`` after all
  (``replay`` does this where a run's time-limited solve answered otherwise).

The hybrid MPC (:class:`platoon.control.controller.HybridMPCPolicy`) and the shipped baseline
(:class:`platoon.control.baseline.PurePursuit`) are written this way.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

__all__ = ["Frame", "Observation", "Decision", "FollowerPolicy", "REQUIRED", "missing_methods"]

#: One camera frame of one robot: ``t`` [s] its capture time, ``x``, ``y`` [m], ``theta`` [rad].
Frame = Mapping[str, float]


@dataclass(frozen=True)
class Observation:
    """What a follower knows when it decides, at sim time ``t``.

    Attributes
    ----------
    t : float
        Sim time of the decision [s]; the command applies from then on for one period.
    tick : int
        The tick's number (``t = tick * Ts``).
    robot, predecessor : str
        The follower deciding and the robot it follows.
    frames : mapping of str to tuple of Frame
        Per robot (itself and its predecessor), the good frames it holds, oldest first: well
        formed, inside the field, each captured after the one before (the newest 16).
    delivered : mapping of str to int
        How many of ``frames[robot]``, the newest ones, were delivered at this tick.
    commands : tuple of (float, float, float)
        Its own commands so far, oldest first: (start time [s], omega_L, omega_R [rad/s]), the
        newest 64.
    extra : mapping
        Room for what later inputs bring (every robot, obstacles, plans received); empty here.
    """

    t: float
    tick: int
    robot: str
    predecessor: str
    frames: Mapping[str, tuple[Frame, ...]]
    delivered: Mapping[str, int]
    commands: tuple[tuple[float, float, float], ...] = ()
    extra: Mapping[str, Any] = field(default_factory=dict)

    def latest(self, robot: str) -> Frame | None:
        """The newest frame held of ``robot``, or None before the first."""
        frames = self.frames.get(robot, ())
        return frames[-1] if frames else None


@dataclass(frozen=True)
class Decision:
    """A controller's answer to one observation.

    Attributes
    ----------
    omega : (float, float)
        Wheel speeds (omega_L, omega_R) [rad/s] to apply from the observation's ``t``.
    d_des : float
        The distance to its predecessor [m] it aims for at this step: the report measures
        spacing against it.
    diagnostics : dict
        Anything else to record in ``mpc/<robot>/diagnostics`` (JSON values).  The shell adds
        ``t``, ``tick``, timing and frame counts; ``feasible`` (default true), ``cost`` (None) and
        ``modes`` ([]) are filled in when absent.
    plan : array (N, 2) or (N, 3), optional
        Its predicted positions (x, y) [m] (and headings [rad]) over a horizon, world frame,
        recorded as ``predicted`` unless the diagnostics already hold one.
    """

    omega: tuple[float, float]
    d_des: float
    diagnostics: dict[str, Any] = field(default_factory=dict)
    plan: np.ndarray | None = None


@runtime_checkable
class FollowerPolicy(Protocol):
    """The protocol a follower's controller meets (see the module docstring)."""

    def __init__(self, cfg: Any, robot: str, rng: np.random.Generator) -> None: ...

    def decide(self, obs: Observation) -> Decision:
        """The command for the instant ``obs.t``."""
        ...


#: The methods a controller class must have.
REQUIRED = ("decide",)


def missing_methods(cls: type) -> list[str]:
    """Which of :data:`REQUIRED` the class ``cls`` lacks (empty: it meets the protocol)."""
    return [name for name in REQUIRED if not callable(getattr(cls, name, None))]
