"""A follower's controller: observations in, wheel command out (pure; no bus, no clock).

It moves to the paper's moving frame (Eq. 3), predicts its predecessor, solves the hybrid MPC
and maps the result back.  Delay compensation (SPEC.md): an observation of itself taken
``latency`` seconds ago is rolled forward by the commands it sent since then.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from platoon.model import exact_step
from platoon.mpc import HybridMPC, MPCParams, Solution

__all__ = ["to_moving_frame", "predict_leader", "FollowerController", "Step", "from_config"]


def to_moving_frame(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """World points (n, 2) in the frame of ``pose`` = (x, y, theta) (Eq. 3)."""
    x, y, th = float(pose[0]), float(pose[1]), float(pose[2])
    c, s = math.cos(th), math.sin(th)
    d = np.asarray(points, dtype=float) - (x, y)
    return np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]])


def predict_leader(
    mode: str, horizon: int, Ts: float, last: np.ndarray, velocity: np.ndarray | None, ahead: float = 0.0
) -> np.ndarray:
    """Predicted leader positions (N, 2) for t+1..t+N.

    Parameters
    ----------
    mode : {"hold", "constant_velocity"}
    last : array (2,)
        Last observed leader position [m].
    velocity : array (2,) or None
        Estimated leader velocity [m/s] (constant-velocity mode; None acts as hold).
    ahead : float
        Age of ``last`` [s] at the current instant (its latency), added to the extrapolation.
    """
    last = np.asarray(last, dtype=float)
    if mode == "hold" or velocity is None:
        return np.tile(last, (horizon, 1))
    if mode != "constant_velocity":
        raise ValueError(f"unknown prediction {mode!r}; expected 'hold' or 'constant_velocity'")
    k = np.arange(1, horizon + 1)[:, None]
    return last + np.asarray(velocity, dtype=float) * (k * Ts + ahead)


@dataclass(frozen=True)
class Step:
    """One control decision: the command, the solution, and the inputs it was made from."""

    omega: np.ndarray
    solution: Solution
    own_pose: np.ndarray
    leader_world: np.ndarray


class FollowerController:
    """Hybrid-MPC follower: ``step(own, lead)`` returns the wheel command to apply now.

    Parameters
    ----------
    params : MPCParams
    prediction : {"hold", "constant_velocity"}
        How the predecessor's future positions are predicted.
    delay_compensation : bool
        Roll the own observed pose forward over its age by the commands already sent.
    backend : str
        HybridMPC backend.
    """

    def __init__(
        self,
        params: MPCParams | None = None,
        *,
        prediction: str = "hold",
        delay_compensation: bool = True,
        backend: str = "enumeration",
    ) -> None:
        if prediction not in ("hold", "constant_velocity"):
            raise ValueError(f"prediction must be 'hold' or 'constant_velocity', got {prediction!r}")
        self.params = params or MPCParams()
        self.prediction = prediction
        self.delay_compensation = delay_compensation
        self.mpc = HybridMPC(self.params, backend=backend)
        self.omega_prev = np.zeros(2)
        # (start time, command) of commands sent, for delay compensation.
        self._sent: deque[tuple[float, np.ndarray]] = deque(maxlen=64)
        self._lead_hist: deque[tuple[float, np.ndarray]] = deque(maxlen=2)

    def reset(self) -> None:
        """Forget commands, leader history and warm starts."""
        self.omega_prev = np.zeros(2)
        self._sent.clear()
        self._lead_hist.clear()
        self.mpc.reset()

    def compensate(self, own: np.ndarray, own_t: float, now: float) -> np.ndarray:
        """Own pose at ``now`` from an observation at ``own_t``, by the commands sent since."""
        pose = np.asarray(own, dtype=float)[:3].copy()
        if not self.delay_compensation or now <= own_t:
            return pose
        p = self.params
        t = own_t
        for i, (start, cmd) in enumerate(self._sent):
            end = self._sent[i + 1][0] if i + 1 < len(self._sent) else now
            a, b = max(start, t), min(end, now)
            if b > a:
                pose = exact_step(pose, cmd, b - a, p.r, p.l)
                t = b
        return pose

    def step(
        self,
        own: np.ndarray,
        lead: np.ndarray,
        *,
        now: float = 0.0,
        own_t: float | None = None,
        lead_t: float | None = None,
    ) -> Step:
        """Decide the command for the instant ``now`` [s].

        Parameters
        ----------
        own : array (3,)
            Observed own pose (x, y, theta), captured at ``own_t`` (default ``now``).
        lead : array (2,) or (3,)
            Observed predecessor position, captured at ``lead_t`` (default ``now``).
        """
        own_t = now if own_t is None else own_t
        lead_t = now if lead_t is None else lead_t
        p = self.params
        pose = self.compensate(own, own_t, now)
        lead_xy = np.asarray(lead, dtype=float)[:2]
        if not self._lead_hist or lead_t > self._lead_hist[-1][0]:
            self._lead_hist.append((lead_t, lead_xy))
        vel = None
        if len(self._lead_hist) == 2:
            (t0, p0), (t1, p1) = self._lead_hist
            vel = (p1 - p0) / (t1 - t0)
        lead_world = predict_leader(self.prediction, p.horizon, p.Ts, lead_xy, vel, now - lead_t)
        lead_local = to_moving_frame(pose, lead_world)
        state = np.array([0.0, 0.0, 0.0, self.omega_prev[0], self.omega_prev[1]])
        sol = self.mpc.solve(state, lead_local)
        omega = np.clip(sol.command, p.omega_min, p.omega_max)
        self.omega_prev = omega.copy()
        self._sent.append((now, omega.copy()))
        return Step(omega=omega, solution=sol, own_pose=pose, leader_world=lead_world)


def from_config(cfg) -> FollowerController:
    """The follower controller a run's :class:`platoon.config.Config` describes."""
    m = cfg.mpc
    return FollowerController(cfg.mpc_params(), prediction=m.prediction,
                              delay_compensation=m.delay_compensation, backend=m.backend)
