"""The PWA model rolled forward over a horizon, and the cost of Eq. 8 along it.

Below both the MPC and its backends, which price and check their answers with it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from platoon.problem.params import MPCParams
from platoon.problem.tracking import TrackingData, compiled, tracking_data

__all__ = ["NO_MODES", "Resimulated", "predict", "resimulate", "trajectory_cost"]


def predict(
    params: MPCParams, q0: np.ndarray, omega: np.ndarray, sequence: tuple[int, ...] | None = None
) -> tuple[np.ndarray, tuple[int, ...]]:
    """Roll the PWA model forward; returns the states (N+1, 3) and the extended modes used.

    Without ``sequence`` each step's mode is the one holding its heading; with it (an optimal
    sequence, whose headings may sit on a region's closed edge) those modes are used.
    """
    omega = np.ascontiguousarray(omega, dtype=float)
    fixed = NO_MODES if sequence is None else np.asarray(sequence, dtype=np.int64)
    states, seq, _ = compiled().roll(
        np.ascontiguousarray(q0, dtype=float),
        omega,
        fixed,
        *params.step_gains,
        params.modes,
    )
    return states, tuple(seq.tolist())


NO_MODES = np.zeros(0, dtype=np.int64)


@dataclass(frozen=True)
class Resimulated:
    """What a wheel-speed sequence really does under the PWA model's own mode rule.

    Attributes
    ----------
    cost : float
        J of Eq. 8, constants included, along the re-simulated states.
    sequence : tuple of int
        The extended mode that holds each theta(k) (half-open cells), k = 0..N-1.
    violation : float
        The largest violation of Eq. 12 [rad/s] or Eq. 13 [m] (0 when every constraint holds).
    """

    cost: float
    sequence: tuple[int, ...]
    violation: float


def trajectory_cost(params: MPCParams, data: TrackingData, omega: np.ndarray, states: np.ndarray) -> float:
    """J of Eq. 8, constants included, of wheel speeds ``omega`` (N, 2).

    ``states`` (N+1, 3) are the poses they lead to, as :func:`predict` gives them.
    """
    q, r = np.asarray(params.Q), np.asarray(params.R)
    du = np.diff(np.vstack([data.q0[3:5], omega]), axis=0)
    return float((q * (states[1:] - data.ref) ** 2).sum() + (r * du**2).sum())


def resimulate(params: MPCParams, state: Any, leader: Any, omega: np.ndarray) -> Resimulated:
    """Run ``omega`` (N, 2) [rad/s] from ``state`` through the PWA model, and price it.

    Each step is taken in the mode that holds its heading (half-open cells): an oracle for the
    answer of any backend, whatever mode sequence that backend reports.
    """
    data = tracking_data(params, state, leader)
    omega = np.asarray(omega, dtype=float).reshape(params.horizon, 2)
    states, seq = predict(params, data.q0, omega)
    cost = trajectory_cost(params, data, omega, states)
    box = max(float(np.max(omega - params.omega_max)), float(np.max(params.omega_min - omega)), 0.0)
    safety = float(np.max(np.einsum("kd,kd->k", data.e, states[1:, :2] - data.pc)))
    return Resimulated(cost, seq, max(box, safety, 0.0))
