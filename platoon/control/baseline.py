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

It draws no random numbers; it plans nothing (no ``plan``).
"""

from __future__ import annotations

import math

import numpy as np

from platoon.config import Config
from platoon.control.controller import roll
from platoon.control.observation import smooth_frames
from platoon.control.protocol import Decision, Observation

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

    def __init__(self, cfg: Config, robot: str, rng: np.random.Generator | None = None) -> None:
        self.cfg, self.robot = cfg, robot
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
        target, used = smooth_frames(obs.frames[obs.predecessor], self.cfg.mpc.lead_window)
        dx, dy = float(target[0] - pose[0]), float(target[1] - pose[1])
        c, s = math.cos(pose[2]), math.sin(pose[2])
        lx, ly = c * dx + s * dy, -s * dx + c * dy
        d = max(math.hypot(lx, ly), 1e-9)
        kappa = 2.0 * ly / (d * d)
        e = d - d_des
        v = self.kp * e + self.ki * (self.integral + e * p.Ts)
        v_safe = (d - p.safe_distance) / p.Ts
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
        }
        return Decision(omega, d_des, diag)
