"""What a controller's answer must be, checked on every decision (issue 35): one definition.

A controller is a user's code: it may raise, return NaN, a plan of the wrong shape, a desired
distance that means nothing, or never return.  :func:`decide_checked` calls ``decide`` and
turns each of those into a :class:`~platoon.errors.ControllerError` whose one line names the
robot, the tick and what was wrong; :func:`problem` says what is wrong with a decision (None:
nothing).  The controller node (either engine) and ``platoon check-controller`` go through them;
an SDK node's commands keep :class:`~platoon.io.follower.Follower`'s own check (finite wheel
speeds), and replay recomputes decisions a run already checked.

A decision is good when:

* ``omega`` is two finite numbers [rad/s] (the world clips them to the wheels' limits);
* ``d_des`` is a finite number > 0 [m];
* ``plan`` is None or an array of shape (n, 2) or (n, 3) of finite numbers, 1 <= n <= N
  (``mpc.horizon``: what a ``radio/ready`` has room for);
* ``diagnostics`` is a mapping (recorded as JSON).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from platoon.control.protocol import Decision, FollowerPolicy, Observation, situated
from platoon.errors import ControllerError, Stalled
from platoon.problem.chain import predecessor

__all__ = ["decide_checked", "problem", "synthetic"]


def _number(v: Any) -> float | None:
    if isinstance(v, bool):
        return None
    try:
        return float(v)
    except (TypeError, ValueError):
        return None


def problem(decision: Any, horizon: int) -> str | None:
    """What is wrong with ``decision`` as a controller's answer (None: nothing); one phrase."""
    if not isinstance(decision, Decision):
        return f"returned {type(decision).__name__}, not a Decision"
    omega = decision.omega
    try:
        pair = [_number(w) for w in omega]
    except TypeError:
        return f"returned wheel speeds {omega!r}: expected two numbers"
    if len(pair) != 2 or any(w is None for w in pair):
        return f"returned wheel speeds {omega!r}: expected two numbers"
    if not all(math.isfinite(w) for w in pair if w is not None):
        return f"returned wheel speeds {tuple(pair)}: not finite"
    d = _number(decision.d_des)
    if d is None or not math.isfinite(d) or d <= 0:
        return f"returned d_des = {decision.d_des!r}: expected a finite distance > 0 m"
    if not isinstance(decision.diagnostics, Mapping):
        return f"returned diagnostics of type {type(decision.diagnostics).__name__}: expected a dict"
    if decision.plan is not None:
        try:
            plan = np.asarray(decision.plan, dtype=float)
        except (TypeError, ValueError):
            return "returned a plan that is not an array of numbers"
        if plan.ndim != 2 or plan.shape[1] not in (2, 3) or not 1 <= plan.shape[0] <= horizon:
            return f"returned a plan of shape {plan.shape}: expected (n, 2) or (n, 3), 1 <= n <= {horizon}"
        if not np.isfinite(plan).all():
            return "returned a plan that is not finite"
    return None


def decide_checked(ctrl: FollowerPolicy, obs: Observation, horizon: int) -> Decision:
    """``ctrl.decide(obs)``, checked: a ControllerError naming the robot, tick and fault, or the decision."""
    try:
        decision = ctrl.decide(obs)
    except Stalled as exc:
        what = f"{_where(obs)}: decide did not return within {exc}"
        raise ControllerError(what, obs.robot, obs.tick) from None
    except Exception as exc:  # noqa: BLE001 - a user's code: whatever it raises is its fault
        what = f"{_where(obs)}: decide raised {type(exc).__name__}: {exc}"
        raise ControllerError(what, obs.robot, obs.tick) from exc
    wrong = problem(decision, horizon)
    if wrong is not None:
        raise ControllerError(f"{_where(obs)}: {wrong}", obs.robot, obs.tick)
    return decision


def _where(obs: Observation) -> str:
    """Whose decide, when: what a ControllerError's message starts with (only built for one)."""
    return f"{obs.robot}'s controller at tick {obs.tick} (t = {obs.t:g} s)"


def _frame(t: float, x: float, y: float, theta: float) -> dict[str, float]:
    return {"t": round(t, 9), "x": x, "y": y, "theta": theta}


def synthetic(cfg: Any, robot: str) -> list[tuple[str, Observation]]:
    """Observations of ``cfg`` a controller of ``robot`` must answer well (``check-controller``).

    From the config's own layout: the first tick (no frame yet), standing, the predecessor
    driving away at a third of the wheels' top speed for a second, a view too old
    (``mpc.max_age``), and, as with maneuvers, out of the chain (leaving to a parking point,
    and parked).  With a radio, the predecessor's plan is held as a heard plan.
    """
    mine = cfg.for_robot(robot)
    Ts, N = mine.mpc.Ts, mine.mpc.horizon
    poses, _ = cfg.layout()
    names = [f"f{k}" for k in range(1, cfg.platoon.followers + 1)]
    me = 1 + names.index(robot)
    own, lead = [float(v) for v in poses[me]], [float(v) for v in poses[me - 1]]
    pred = predecessor(robot)
    speed = mine.robot.r * mine.mpc.omega_max / 3.0
    hears = pred in cfg.listening().get(robot, ())

    def obs(tick: int, shift: float = 0.0, age: int = 0, extra: dict | None = None) -> Observation:
        seen = range(max(0, tick - age - 3), tick - age + 1)
        head = lead[2]
        ahead = [
            _frame(k * Ts, lead[0] + shift * k / max(tick, 1) * math.cos(head),
                   lead[1] + shift * k / max(tick, 1) * math.sin(head), head)
            for k in seen
        ]  # fmt: skip
        frames = {robot: tuple(_frame(k * Ts, *own) for k in seen), pred: tuple(ahead)}
        more = dict(extra or {})
        if hears:
            f = ahead[-1]
            plan = [[f["x"] + speed * Ts * j * math.cos(head), f["y"] + speed * Ts * j * math.sin(head), head]
                    for j in range(1, N + 1)]  # fmt: skip
            more["plans"] = {pred: {"t": f["t"], "tick": tick - age, "robot": pred, "plan": plan}}
        return situated(
            Observation(tick * Ts, tick, robot, pred, frames, {robot: 1, pred: 1}, ()), more, chain, obstacles
        )

    chain, obstacles = tuple(["leader", *names]), tuple(cfg.world.obstacles)
    drive = round(1.0 / Ts)
    first = situated(Observation(0.0, 0, robot, pred, {}, {}, ()), {}, chain, obstacles)
    out = [("first tick, no frame yet", first)]
    out.append(("standing behind its predecessor", obs(3)))
    out.append(("its predecessor drives away for 1 s", obs(drive, shift=speed * drive * Ts)))
    stale = math.ceil(mine.mpc.max_age / Ts) + 2
    out.append((f"a view {stale} ticks old (mpc.max_age)", obs(drive + stale, age=stale)))
    park = [own[0], own[1] + 0.2]
    out.append(
        ("out of the chain, leaving to a parking point", obs(5, extra={"role": "leaving", "park": park}))
    )
    out.append(("out of the chain, parked", obs(5, extra={"role": "parked"})))
    return out


def filled_fields(cfg: Any, robot: str) -> list[str]:
    """What an :class:`Observation` of ``robot`` holds in a run of ``cfg``, one phrase per field."""
    everyone = cfg.mpc.avoid == "all" or bool(cfg.events)
    hears = cfg.listening().get(robot, ())
    out = [
        "t, tick, robot, predecessor, delivered, commands",
        "frames: every robot's"
        if everyone
        else f"frames: its own and its predecessor's ({predecessor(robot)})",
        f"plans: of {', '.join(hears)}, each with its age" if hears else "plans: empty (no radio)",
        "chain, place: the chain in force" + (" (maneuvers change it)" if cfg.events else ""),
    ]
    if cfg.events:
        out.append("role, park, opening: out of the chain, or opening a gap for a joiner")
    n = len(cfg.world.obstacles)
    out.append(f"obstacles: {n}" if n else "obstacles: none")
    return out
