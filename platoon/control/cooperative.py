"""What a follower makes of the plans it hears over the radio (issue 27): its predecessor's prediction.

A follower that holds a plan of its predecessor no older than ``radio.max_age`` takes the
positions it says for the horizon (:func:`platoon.problem.radio.align_plan`) as the predecessor's
prediction instead of ``mpc.prediction``'s; without one it falls back to ``mpc.prediction`` for
that tick, and says so in its diagnostics (``plan_age``, ``fallback``).

A follower that also hears the leader (``predecessor_leader``, constant spacing) moves that
prediction towards where its predecessor *should* be: on the leader's path (the first pose of
each leader plan it received), (k - 1) desired distances of arc behind where the leader plans
to be, k its place in the chain.  The point it aims d_des behind is ``(1 - w)`` the
predecessor's planned position plus ``w`` that ideal one (``w = radio.leader_weight``).  An
error of a robot ahead then reaches the robots behind weakened by ``1 - w`` at each link,
instead of whole (docs/design.md).  Eq. 13 keeps to the predecessor's observed position
whatever the plans say.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from platoon.config import Config
from platoon.control.protocol import Observation
from platoon.problem.chain import follower_index
from platoon.problem.radio import align_plan
from platoon.problem.trail import Trail

__all__ = ["PlanUse", "SPAN", "leave_point", "widen"]

#: [m] from its parking point at which a leaving robot parks (stops for good)
PARKED = 0.01

#: The most arc [m] one robot of the chain takes on the leader's path: d_des with a time gap of
#: a few seconds at full speed, and more than any robot of the shipped configs.
SPAN = 0.6


class PlanUse:
    """One follower's use of the plans it holds: the predecessor's prediction over its horizon.

    Parameters
    ----------
    cfg : Config
        The run's config as this follower has it.
    robot : str
        The follower.
    """

    def __init__(self, cfg: Config, robot: str) -> None:
        self.cfg, self.robot = cfg, robot
        hears = cfg.listening().get(robot, ())
        self.place = follower_index(robot)  # its place in the chain, unless a maneuver's says
        # The leader's path matters only to a follower with robots between it and the leader, and
        # only with constant spacing: with a time gap each robot's d_des follows its own speed, so
        # no point of the leader's path says where a predecessor should be (tried: the chain's
        # spacing errors grew eight- to thirteen-fold along K = 10, the leader's own speed or the
        # follower's); the predecessor's plan alone is used then.
        self.with_leader = (
            "leader" in hears
            and (self.place > 1 or bool(cfg.events))
            and cfg.radio.leader_weight > 0
            and cfg.platoon.spacing == "constant"
        )
        self.weight = cfg.radio.leader_weight if self.with_leader else 0.0
        # (k - 1) desired distances of arc, each at most SPAN, and some to spare.
        # With maneuvers its place may grow, up to every follower of the run.
        most = cfg.platoon.followers if cfg.events else self.place
        self.leader_path = Trail((most - 1) * SPAN + 0.3)
        self.leader_tick = -1

    def _leader(self, held: dict[str, Any]) -> None:
        """A newer leader plan: its first position onto the leader's path (straight behind at first)."""
        if held["tick"] <= self.leader_tick:
            return
        x, y, *rest = held["plan"][0]
        if self.leader_tick < 0:  # the chain starts in a line behind the leader (Config.layout)
            th, keep = (float(rest[0]) if rest else 0.0), self.leader_path.keep
            self.leader_path.push(x - keep * math.cos(th), y - keep * math.sin(th))
        self.leader_path.push(float(x), float(y))
        self.leader_tick = held["tick"]

    def _fresh(self, obs: Observation, robot: str) -> tuple[dict[str, Any] | None, float | None]:
        """The plan held of ``robot`` and its age [s]; the plan None when too old (or none)."""
        held = obs.extra.get("plans", {}).get(robot)
        if held is None:
            return None, None
        age = round(obs.t - held["t"], 9)
        fresh = self.cfg.mpc.Ts - 1e-9 <= age <= self.cfg.radio.max_age
        return (held if fresh else None), age

    def prediction(self, obs: Observation, d_des: float) -> tuple[np.ndarray | None, dict[str, Any]]:
        """The predecessor's positions (N, 2) [m] over the horizon, or None (fall back); diagnostics.

        ``d_des`` [m] is the follower's desired distance at this step.
        """
        Ts, N = self.cfg.mpc.Ts, self.cfg.mpc.horizon
        held, age = self._fresh(obs, obs.predecessor)
        if held is None:
            return None, {"plan_age": age, "fallback": True}
        pts = align_plan(np.asarray(held["plan"], dtype=float)[:, :2], held["t"], obs.t, Ts, N)
        said: dict[str, Any] = {"plan_age": age, "fallback": False, "plan_tick": held["tick"]}
        place = int(obs.extra.get("place", self.place))
        if self.with_leader and place > 1:
            lead, lead_age = self._fresh(obs, "leader")
            if lead is not None:
                self._leader(lead)
                ahead = align_plan(np.asarray(lead["plan"], dtype=float)[:, :2], lead["t"], obs.t, Ts, N)
                ideal = self._ideal(ahead, (place - 1) * d_des)
                if ideal is not None:
                    pts = (1.0 - self.weight) * pts + self.weight * ideal
                    said["leader_tick"] = lead["tick"]
            said["leader_plan_age"] = lead_age
        return pts, said

    def _ideal(self, ahead: np.ndarray, arc: float) -> np.ndarray | None:
        """Where the predecessor should be at each step: ``arc`` [m] behind the leader's plan, on its path."""
        out = []
        for x, y in ahead.tolist():
            at = self.leader_path.behind(arc, (x, y))
            if at is None:
                return None
            out.append(at[:2])
        return np.array(out)


def leave_point(own: Mapping[str, float] | None, park: Any, d_des: float, t: float) -> dict[str, Any] | None:
    """A leaving robot's virtual predecessor: d_des beyond its parking point, seen at ``t``.

    Following it the robot drives to the point (Eq. 13 keeps it d_safe from the virtual one,
    eps short of the point); None once it is within ``PARKED`` of it (or has no view of itself).
    """
    if own is None or park is None:
        return None
    dx, dy = float(park[0]) - own["x"], float(park[1]) - own["y"]
    dist = math.hypot(dx, dy)
    if dist < PARKED:
        return None
    return {"t": t, "x": float(park[0]) + d_des * dx / dist, "y": float(park[1]) + d_des * dy / dist}


def widen(points: np.ndarray, pose: np.ndarray, extra: float) -> np.ndarray:
    """``points`` (N, 2) moved ``extra`` [m] towards ``pose``: the reference d_des behind them opens a gap."""
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    d = pts - np.asarray(pose, dtype=float)[:2]
    norm = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)[:, None]
    return pts - extra * d / norm
