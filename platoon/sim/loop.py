"""Single-process closed loop: scripted leader, chained hybrid-MPC followers, Eq. 4 as plant.

No camera, no bus: each follower sees the true poses at the control instants.  It is the
reference the multi-process platoon is checked against, and what ``platoon demo`` runs.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from platoon.config import Config
from platoon.control.controller import from_config as controller_from_config
from platoon.problem.chain import robot_names
from platoon.problem.leader import profile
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
    params = cfg.mpc_params()
    Ts, r, l = params.Ts, params.r, params.l
    prof = profile(cfg.leader.profile)
    ctrls = [controller_from_config(cfg) for _ in range(K)]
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
        omega[n, 0] = prof.wheels(t, r, l)
        for k, ctrl in enumerate(ctrls):
            st = ctrl.step(poses[n, k + 1], poses[n, k], now=t)
            omega[n, k + 1] = st.omega
            ref[n, k] = st.reference_world
            feas[n, k] = st.solution.feasible
            solve_ms[n, k] = st.solution.solve_time * 1e3
        for j in range(K + 1):
            poses[n + 1, j] = exact_step(poses[n, j], omega[n, j], Ts, r, l)
    return SimResult(robot_names(K), np.arange(steps) * Ts, poses, omega, ref, feas, solve_ms)
