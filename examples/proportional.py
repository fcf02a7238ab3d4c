"""The README's ``Proportional``, complete: steer at the predecessor, speed by the spacing error.

    PYTHONPATH=examples platoon run --set controller.kind=proportional:Proportional
    PYTHONPATH=examples platoon run --set controller.kind=proportional:Proportional \
        --set platoon.topology=predecessor        # steers by its predecessor's plan, heard over the radio

Each tick it aims at its predecessor: where the predecessor's plan (``obs.plans``, typed, with its
age) puts it one period ahead when a fresh one is held, else its newest frame.  Speed is
``gain * (distance - d_des)``, never faster than keeps the distance at least d_safe + margin at
the next instant (Eq. 13's distance, against the newest frame); the wheels are scaled together to
their limits.  It sends its own arc as its plan when someone hears it, so a chain of them
cooperates.  Everything is from the ``cfg`` it is given: its own robot's wheels and limits.
"""

from __future__ import annotations

import math

from platoon.control.protocol import Decision, Observation


class Proportional:
    """A proportional follower (see the module docstring)."""

    #: it steers by the plans it hears (platoon's run header names kinds that do not)
    uses_plans = True

    def __init__(self, cfg, robot: str, rng) -> None:
        self.p = cfg.mpc_params()  # its own robot's r, l, limits, d_safe, margin, Ts, horizon
        self.gain = 2.0  # [1/s]
        self.max_age = cfg.radio.max_age  # a plan older than this is not used [s]
        self.hears = robot in cfg.listening()  # someone's plans come to it over the radio
        self.sends = any(robot in heard for heard in cfg.listening().values())

    def decide(self, obs: Observation) -> Decision:
        """The wheel command for ``obs.t`` [rad/s], d_des [m], its diagnostics and its arc."""
        p = self.p
        d_des = p.d_safe + p.margin + p.eps
        own, seen = obs.latest(obs.robot), obs.latest(obs.predecessor)
        if own is None or seen is None:
            return Decision((0.0, 0.0), d_des, {"feasible": False, "status": "no_observation"})
        plan = obs.plans.get(obs.predecessor)
        fresh = plan is not None and plan.age <= self.max_age
        target = plan.at(obs.t + p.Ts, p.Ts)[:2] if fresh else (seen["x"], seen["y"])
        x, y, th = own["x"], own["y"], own["theta"]
        lx, ly = _ahead_of(x, y, th, *target)
        d = max(math.hypot(lx, ly), 1e-9)
        kappa = 2.0 * ly / (d * d)  # the arc through the target
        v_safe = (math.hypot(*_ahead_of(x, y, th, seen["x"], seen["y"])) - p.safe_distance) / p.Ts
        v = max(0.0, min(self.gain * (d - d_des), v_safe))
        wl, wr = (v - 0.5 * kappa * v * p.l) / p.r, (v + 0.5 * kappa * v * p.l) / p.r
        scale = min([1.0] + [p.omega_max / abs(w) for w in (wl, wr) if abs(w) > p.omega_max])
        omega = (wl * scale, wr * scale)
        # "fallback" as platoon's own controllers say it: the report's fallback share
        diag = (
            {"fallback": not fresh, "plan_age": plan.age if plan is not None else None} if self.hears else {}
        )
        return Decision(omega, d_des, diag, self._arc(x, y, th, omega) if self.sends else None)

    def _arc(self, x: float, y: float, th: float, omega: tuple[float, float]) -> list[list[float]]:
        """Where it will be at the next instants if it holds ``omega`` (a unicycle, Euler steps)."""
        p, out = self.p, []
        v, w = p.r * (omega[0] + omega[1]) / 2.0, p.r * (omega[1] - omega[0]) / p.l
        for _ in range(p.horizon):
            x, y, th = x + v * p.Ts * math.cos(th), y + v * p.Ts * math.sin(th), th + w * p.Ts
            out.append([x, y])
        return out


def _ahead_of(x: float, y: float, th: float, tx: float, ty: float) -> tuple[float, float]:
    """The point (tx, ty) in the robot's own frame at (x, y, th): ahead, to the left [m]."""
    dx, dy = tx - x, ty - y
    return math.cos(th) * dx + math.sin(th) * dy, -math.sin(th) * dx + math.cos(th) * dy
