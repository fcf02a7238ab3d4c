"""Single-process closed loop: scripted leader, chained followers, Eq. 4 as plant.

No camera, no bus: each follower's controller (``controller.kind``, the hybrid MPC by default)
sees the true poses at the control instants, as one frame each of itself and its predecessor.  It is the
reference the multi-process platoon is checked against, and what ``platoon demo`` runs.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from platoon.config import Config
from platoon.control.leaders import leader_path
from platoon.control.protocol import Observation
from platoon.control.registry import build as build_controller
from platoon.problem.chain import robot_names
from platoon.problem.model import exact_step

__all__ = ["SimResult", "robot_names", "simulate"]


@dataclass
class SimResult:
    """Trajectories of a closed-loop run.

    Attributes
    ----------
    t : array (T,)
        Control instants [s].
    poses : array (T+1, K+1, 3)
        True poses at each instant and after the last step.
    omega : array (T, K+1, 2)
        Wheel commands applied over each step.
    reference : array (T, K, 3)
        Each follower's q_e(1|t) at each step (world frame).
    feasible : array (T, K) of bool
    solve_ms : array (T, K)
    """

    names: list[str]
    t: np.ndarray
    poses: np.ndarray
    omega: np.ndarray
    reference: np.ndarray
    feasible: np.ndarray
    solve_ms: np.ndarray

    def gaps(self) -> np.ndarray:
        """Distance from each follower to its predecessor, (T+1, K) [m]."""
        d = self.poses[:, 1:, :2] - self.poses[:, :-1, :2]
        return np.hypot(d[..., 0], d[..., 1])


def _frame(t: float, pose: np.ndarray) -> dict[str, float]:
    """A true pose at ``t`` [s] as a camera frame (no noise, no delay)."""
    x, y, th = pose.tolist()
    return {"t": t, "x": x, "y": y, "theta": th}


def simulate(
    cfg: Config,
    followers: int | None = None,
    duration: float | None = None,
    on_tick: Callable[[int], None] | None = None,
) -> SimResult:
    """Run the closed loop for ``duration`` [s] (default from the config).

    ``on_tick(n)`` is called as tick n begins (after every controller is built), so a caller with
    a clock can time the running phase apart from the start-up.
    """
    K = cfg.platoon.followers if followers is None else followers
    T_end = cfg.sim.duration if duration is None else duration
    Ts = cfg.mpc.Ts
    prof = leader_path(cfg)
    names = robot_names(K)
    # Each robot on its own wheels (radius, track [m]): a heterogeneous platoon's.
    wheels = [(c.robot.r, c.robot.l) for c in (cfg.for_robot(n) for n in names)]
    every = cfg.mpc.avoid == "all"
    ctrls = [build_controller(cfg, me) for me in names[1:]]
    sent: list[list[tuple[float, float, float]]] = [[] for _ in range(K)]
    steps = int(round(T_end / Ts))
    poses = np.empty((steps + 1, K + 1, 3))
    poses[0] = cfg.layout(K)[0]
    omega = np.zeros((steps, K + 1, 2))
    ref = np.zeros((steps, K, 3))
    feas = np.zeros((steps, K), dtype=bool)
    solve_ms = np.zeros((steps, K))
    for n in range(steps):
        if on_tick is not None:
            on_tick(n)
        t = n * Ts
        omega[n, 0] = prof.wheels(t, *wheels[0])
        for k, ctrl in enumerate(ctrls):
            own, lead = _frame(t, poses[n, k + 1]), _frame(t, poses[n, k])
            frames = {names[k + 1]: (own,), names[k]: (lead,)}
            if every:  # mpc.avoid = "all": it sees every robot
                frames.update({m: (_frame(t, poses[n, j]),) for j, m in enumerate(names) if m not in frames})
            obs = Observation(
                t,
                n,
                names[k + 1],
                names[k],
                frames,
                {m: 1 for m in frames},
                tuple(sent[k][-64:]),
            )
            dec = ctrl.decide(obs)
            omega[n, k + 1] = dec.omega
            sent[k].append((t, float(dec.omega[0]), float(dec.omega[1])))
            ref[n, k] = dec.diagnostics.get("reference", (np.nan, np.nan, np.nan))
            feas[n, k] = dec.diagnostics.get("feasible", True)
            solve_ms[n, k] = dec.diagnostics.get("solver_ms", 0.0)
        for j in range(K + 1):
            poses[n + 1, j] = exact_step(poses[n, j], omega[n, j], Ts, *wheels[j])
    return SimResult(names, np.arange(steps) * Ts, poses, omega, ref, feas, solve_ms)
