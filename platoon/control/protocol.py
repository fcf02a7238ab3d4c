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

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

__all__ = [
    "Frame", "Plan", "Observation", "Decision", "FollowerPolicy", "REQUIRED", "missing_methods", "situated",
    "situation",
]  # fmt: skip

#: One camera frame of one robot: ``t`` [s] its capture time, ``x``, ``y`` [m], ``theta`` [rad].
Frame = Mapping[str, float]


@dataclass(frozen=True)
class Plan:
    """A plan received over the radio: where ``robot`` said, at ``t``, it would be.

    Attributes
    ----------
    robot : str
        Its sender.
    tick : int
        The tick it was made at.
    t : float
        Sim time it was made at [s].
    positions : tuple of tuple of float
        Its rows (x, y) or (x, y, theta) [m, m, rad] for ``t + Ts``, ``t + 2 Ts``, ...
    age : float
        ``obs.t - t`` [s]: how old it is at the decision (at least one period: the radio's
        latency).
    """

    robot: str
    tick: int
    t: float
    positions: tuple[tuple[float, ...], ...]
    age: float

    def at(self, when: float, Ts: float) -> tuple[float, ...]:
        """Its row for sim time ``when`` [s] (held at its last beyond its end; its first before)."""
        i = int(round((when - self.t) / Ts)) - 1
        return self.positions[min(max(i, 0), len(self.positions) - 1)]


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
        What the node gives beside, untyped, for controllers written against it: ``plans``,
        ``place``, ``opening``, ``role``, ``park`` (the typed fields below say the same).
    plans : mapping of str to Plan
        The plans it holds of the robots it hears over the radio, by sender, each with its age
        (empty without a radio, or before the first arrives).
    chain : tuple of str
        The chain in force, leader first (maneuvers change it; else the run's own order).
    place : int
        Its place in the chain (1: right behind the leader); 0 while it is out of it.
    role : str or None
        None in the chain; ``"leaving"`` (driving to ``park``) or ``"parked"`` out of it.
    park : (float, float) or None
        Where a leaving robot parks [m].
    opening : float
        How far it has opened its gap for a robot joining ahead of it, 0 (none) to 1.
    obstacles : tuple of Obstacle
        The floor's static obstacles (``world.obstacles``; :mod:`platoon.problem.obstacles`).

    ``frames`` holds every robot's frames when it guards against all of them
    (``mpc.avoid = "all"``) or in a run with maneuvers; else its own and its predecessor's.
    """

    t: float
    tick: int
    robot: str
    predecessor: str
    frames: Mapping[str, tuple[Frame, ...]]
    delivered: Mapping[str, int]
    commands: tuple[tuple[float, float, float], ...] = ()
    extra: Mapping[str, Any] = field(default_factory=dict)
    plans: Mapping[str, Plan] = field(default_factory=dict)
    chain: tuple[str, ...] = ()
    place: int = 0
    role: str | None = None
    park: tuple[float, float] | None = None
    opening: float = 0.0
    obstacles: tuple[Any, ...] = ()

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


def situated(
    obs: Observation, extra: Mapping[str, Any], chain: Sequence[str], obstacles: tuple[Any, ...] = ()
) -> Observation:
    """``obs`` with the node's ``extra`` and the typed fields it says the same of.

    ``extra`` as the node fills it (``plans`` as received messages, ``place``, ``opening``,
    ``role``, ``park``), ``chain`` the chain in force: one derivation for every shell (the
    controller node, the SDK, replay, the one-process engine, ``check-controller``).
    """
    return Observation(
        obs.t, obs.tick, obs.robot, obs.predecessor, obs.frames, obs.delivered, obs.commands,
        **situation(obs.t, obs.robot, extra, chain, obstacles),
    )  # fmt: skip


def situation(
    t: float, robot: str, extra: Mapping[str, Any], chain: Sequence[str], obstacles: tuple[Any, ...] = ()
) -> dict[str, Any]:
    """The fields :func:`situated` gives an observation of ``robot`` at ``t`` [s], by name.

    For a shell that builds its observation whole (:class:`platoon.io.follower.Follower`): one
    frozen dataclass built, not one built and then replaced (a tenth of a decision's glue).
    """
    chain = tuple(chain)
    role = extra.get("role")
    place = extra.get("place", chain.index(robot) if robot in chain and role is None else 0)
    park = extra.get("park")
    plans = {
        r: Plan(m["robot"], int(m["tick"]), float(m["t"]), tuple(tuple(map(float, row)) for row in m["plan"]),
                round(t - float(m["t"]), 9))
        for r, m in (extra.get("plans") or {}).items()
    }  # fmt: skip
    return {
        "extra": extra,
        "plans": plans,
        "chain": chain,
        "place": int(place),
        "role": role,
        "park": (float(park[0]), float(park[1])) if park is not None else None,
        "opening": float(extra.get("opening", 0.0)),
        "obstacles": tuple(obstacles),
    }


#: The methods a controller class must have.
REQUIRED = ("decide",)


def missing_methods(cls: type) -> list[str]:
    """Which of :data:`REQUIRED` the class ``cls`` lacks (empty: it meets the protocol)."""
    return [name for name in REQUIRED if not callable(getattr(cls, name, None))]
