"""The PWA model rolled forward over a horizon, and the cost of Eq. 8 along it.

Below both the MPC and its backends, which price and check their answers with it.
"""

from __future__ import annotations

import numpy as np

from platoon.problem.params import MPCParams
from platoon.problem.tracking import TrackingData, compiled

__all__ = ["NO_MODES", "predict", "trajectory_cost"]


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


def trajectory_cost(params: MPCParams, data: TrackingData, omega: np.ndarray, states: np.ndarray) -> float:
    """J of Eq. 8, constants included, of wheel speeds ``omega`` (N, 2).

    ``states`` (N+1, 3) are the poses they lead to, as :func:`predict` gives them.
    """
    q, r = np.asarray(params.Q), np.asarray(params.R)
    du = np.diff(np.vstack([data.q0[3:5], omega]), axis=0)
    return float((q * (states[1:] - data.ref) ** 2).sum() + (r * du**2).sum())
