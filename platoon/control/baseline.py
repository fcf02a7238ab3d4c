"""A baseline to compare the hybrid MPC with: pure pursuit on the predecessor, PI on the spacing.

``controller.kind = "pure_pursuit"``.  Each tick, from the same frames the MPC gets:

1. its own pose: the newest own frame rolled forward to now by the commands sent since it was
   captured (Eq. 4, exactly as the MPC's delay compensation), and the predecessor's position:
   the mean of its frames within ``mpc.lead_window`` of the newest (as the MPC);
2. **steering** (pure pursuit): the arc through the predecessor, curvature
   kappa = 2 y / d^2, with (x, y) the predecessor in its own frame and d the distance;
3. **speed** (PI on the spacing error e = d - d_des, d_des the MPC's desired distance):
   v = kp e + ki * integral(e), the integral frozen while the speed is at a limit;
4. **safety, by its own rule** (Eq. 13's distance, d_safe + margin, kept against the
   predecessor held where it was last seen, as the MPC's ``hold`` prediction): in one period
   the robot moves at most |v| Ts, so v <= (d - d_safe - margin) / Ts keeps the gap at least
   d_safe + margin at the next instant.  Inside that distance the bound is negative and the
   robot backs off at that speed (straight back, along its heading), if the predecessor is
   ahead of it; it never drives forwards then;
5. the wheels (v -+ kappa v l / 2) / r, both scaled down together (the same arc, slower) until
   each is within [omega_min, omega_max].

With a radio (``platoon.topology`` or ``radio.listen``), a fresh plan of the predecessor
(no older than ``radio.max_age``, as the MPC takes one: :class:`platoon.control.cooperative.PlanUse`)
stands in for its frames in 2 and 3: the predecessor where its plan puts it one period ahead.
The safety bound of 4 keeps to the frames (where it was last seen).  Diagnostics say
``fallback`` and ``plan_age`` as the MPC's do.

When someone hears it, it sends as its ``plan`` where its command takes it over the horizon
(the arc of this period's wheel speeds, held: Eq. 4 exactly), so a chain of them cooperates.
It draws no random numbers.
"""

from __future__ import annotations

import math

import numpy as np

from platoon.config import Config
from platoon.control.controller import roll
from platoon.control.cooperative import PlanUse
from platoon.control.observation import smooth_frames
from platoon.control.protocol import Decision, Observation
from platoon.problem.model import exact_step

__all__ = ["PurePursuit"]


class PurePursuit:
    """Pure pursuit with PI spacing (see the module docstring for the rule).

    Parameters
    ----------
    cfg : Config
        Gains ``controller.kp`` [1/s] and ``controller.ki`` [1/s^2]; the robot, the wheel limits,
        d_safe, the margin and the spacing policy from ``mpc``/``robot`` as the MPC takes them.
    robot : str
    rng : numpy.random.Generator
        Unused.
    """

    #: it steers by the plans it hears over the radio (the run's header says so of kinds that do not)
    uses_plans = True

    def __init__(self, cfg: Config, robot: str, rng: np.random.Generator | None = None) -> None:
        self.cfg, self.robot = cfg, robot
        #: what it makes of the plans it hears (None: it hears no one)
        hears = cfg.listening()
        self.plans = PlanUse(cfg, robot) if robot in hears else None
        #: whether anyone hears it: then each decision carries its plan
        self.sends = any(robot in v for v in hears.values())
        self.params = cfg.mpc_params()
        self.kp, self.ki = cfg.controller.kp, cfg.controller.ki
        self.integral = 0.0  # of the spacing error [m s]
        self.omega_prev = (0.0, 0.0)

    def _own_pose(self, obs: Observation, frame) -> np.ndarray:
        """The own frame rolled forward to ``obs.t`` by the commands sent since its capture."""
        pose = np.array([frame["x"], frame["y"], frame["theta"]], dtype=float)
        sent = [(start, (wl, wr)) for start, wl, wr in obs.commands]
        return roll(pose, frame["t"], obs.t, sent, self.params.r, self.params.l)

    def decide(self, obs: Observation) -> Decision:
        """The wheel command for ``obs.t`` (see the module docstring)."""
        p = self.params
        d_des = p.desired_distance(self.omega_prev)
        own, lead = obs.latest(obs.robot), obs.latest(obs.predecessor)
        if own is None or lead is None or max(obs.t - own["t"], obs.t - lead["t"]) > self.cfg.mpc.max_age:
            self.omega_prev = (0.0, 0.0)
            status = "no_observation" if own is None or lead is None else "stale"
            return Decision((0.0, 0.0), d_des, {"feasible": False, "status": status, "margin": p.margin})
        pose = self._own_pose(obs, own)
        seen, used = smooth_frames(obs.frames[obs.predecessor], self.cfg.mpc.lead_window)
        planned, said = self.plans.prediction(obs, d_des) if self.plans is not None else (None, {})
        target = planned[0] if planned is not None else seen  # one period ahead, by its plan
        lx, ly = _in_frame(pose, target)
        d = max(math.hypot(lx, ly), 1e-9)
        kappa = 2.0 * ly / (d * d)
        e = d - d_des
        v = self.kp * e + self.ki * (self.integral + e * p.Ts)
        d_seen = max(math.hypot(*_in_frame(pose, seen)), 1e-9)  # Eq. 13's: where it was last seen
        v_safe = (d_seen - p.safe_distance) / p.Ts
        v = min(v, v_safe)
        if v < 0 and (v_safe >= 0 or lx <= 0):
            v = 0.0  # back off only to keep Eq. 13's distance, and only from a robot ahead
        wl, wr = (v - 0.5 * kappa * v * p.l) / p.r, (v + 0.5 * kappa * v * p.l) / p.r
        scale = 1.0
        for w in (wl, wr):
            if w > p.omega_max:
                scale = min(scale, p.omega_max / w)
            elif w < p.omega_min:
                scale = min(scale, p.omega_min / w)
        if scale == 1.0 and v == self.kp * e + self.ki * (self.integral + e * p.Ts):
            self.integral += e * p.Ts  # anti-windup: integrate only while nothing limits v
        omega = (wl * scale, wr * scale)
        self.omega_prev = omega
        diag = {
            "feasible": True,
            "margin": p.margin,
            "own_t": own["t"],
            "lead_t": lead["t"],
            "lead_frames": used,
            "pose": pose.tolist(),
            "spacing_error": e,
            "curvature": kappa,
            **said,
        }
        return Decision(omega, d_des, diag, self._plan(pose, omega) if self.sends else None)

    def _plan(self, pose: np.ndarray, omega: tuple[float, float]) -> np.ndarray:
        """Its positions (N, 2) [m] at the next N instants if it holds ``omega`` from ``pose``."""
        p, out, wheels = self.params, [], np.asarray(omega, dtype=float)
        for _ in range(p.horizon):
            pose = exact_step(pose, wheels, p.Ts, p.r, p.l)
            out.append([float(pose[0]), float(pose[1])])
        return np.array(out)


def _in_frame(pose: np.ndarray, point) -> tuple[float, float]:
    """``point`` (x, y) [m] in the robot's own frame at ``pose`` (x ahead, y to the left)."""
    dx, dy = float(point[0] - pose[0]), float(point[1] - pose[1])
    c, s = math.cos(pose[2]), math.sin(pose[2])
    return c * dx + s * dy, -s * dx + c * dy
