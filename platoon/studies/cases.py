"""Seeded random MPC steps (state, leader prediction): the cases of the benchmarks and tests.

Half the cases are in the paper's moving frame (x = y = theta = 0), half in a world frame; the
predecessor is in any direction, ahead or behind, at 2-40 cm, so some cases are closer than
d_safe and infeasible; previous wheel speeds anywhere in the limits; leader predictions held or
moving at up to 0.12 m/s per axis.
"""

from __future__ import annotations

import math

import numpy as np

from platoon.problem.params import MPCParams

__all__ = ["random_case", "random_cases"]


def random_case(
    rng: np.random.Generator, params: MPCParams, i: int, heading: float = math.pi
) -> tuple[np.ndarray, np.ndarray]:
    """Case number ``i`` from ``rng``: the moving frame for even ``i``, a world frame for odd.

    World-frame headings are uniform in [-heading, heading] [rad] (beyond one turn, too, when
    ``heading`` > pi).  Returns the state (5,) and the leader positions (N, 2).
    """
    N = params.horizon
    if i % 2 == 0:
        x = y = th = 0.0
    else:
        x, y = rng.uniform(-1.0, 1.0, 2)
        th = rng.uniform(-heading, heading)
    w_prev = rng.uniform(params.omega_min, params.omega_max, 2)
    ang = rng.uniform(-math.pi, math.pi)
    dist = rng.uniform(0.02, 0.4)
    lead = np.array([x, y]) + dist * np.array([math.cos(ang), math.sin(ang)])
    vel = rng.uniform(-0.12, 0.12, 2) if rng.random() < 0.5 else np.zeros(2)
    leader = lead + vel * params.Ts * np.arange(1, N + 1)[:, None]
    return np.array([x, y, th, *w_prev]), leader


def random_cases(
    params: MPCParams, count: int, seed: int, heading: float = math.pi
) -> list[tuple[np.ndarray, np.ndarray]]:
    """``count`` seeded cases for horizon ``params.horizon`` (see :func:`random_case`)."""
    rng = np.random.default_rng(seed)
    return [random_case(rng, params, i, heading) for i in range(count)]
