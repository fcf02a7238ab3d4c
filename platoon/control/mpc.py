"""The hybrid MPC of Akiba, Zanma and Ishida (2010): parameters, solution and controller.

``HybridMPC(params).solve(state, leader)`` returns the optimum of Eqs. 8-13 over every mode
sequence.  Backends (one adapter each): ``"enumeration"`` (default; exact, ProxSuite QPs, see
:mod:`platoon.solvers.enumeration`), ``"cplex"`` (the MLD form as one MIQP, the paper's method, see
:mod:`platoon.solvers.cplex`), ``"daqp"`` (the same MIQP on DAQP's open-source branch and bound, see
:mod:`platoon.solvers.daqp`) and ``"brute"`` (every sequence, no pruning; for tests).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from platoon.problem.model import mode_angle
from platoon.problem.params import BACKENDS, MPCParams, finite_number
from platoon.problem.predict import NO_MODES
from platoon.problem.tracking import TrackingData, compiled, tracking_data

if TYPE_CHECKING:
    from platoon.solvers.result import Backend

__all__ = [
    "MPCParams",
    "Solution",
    "HybridMPC",
    "fallback_command",
    "load_step_kernels",
]


@dataclass
class Solution:
    """Result of one MPC step.

    Attributes
    ----------
    feasible : bool
        Whether any mode sequence satisfies every constraint.
    cost : float
        J of Eq. 8, constants included; ``inf`` when infeasible.
    du : array (N, 2)
        u(k|t) = omega(k|t) - omega(k-1|t) [rad/s].
    omega : array (N, 2)
        omega(k|t) [rad/s]; ``omega[0]`` is the command to apply.
    modes : tuple of int
        Paper mode index 1..L used at each step k = 0..N-1.
    sequence : tuple of int
        The same modes as extended (unwrapped) indices.
    states : array (N+1, 3)
        Predicted (x, y, theta) through the PWA model, from the current state.
    reference : array (N, 3)
        q_e(k+1|t).
    backend : str
    status : str
        ``"optimal"``; ``"infeasible"`` with the fallback applied; ``"time_limit"``: the time
        budget ran out, and this is the best answer found by then (the fallback if none was).
    sequences : int
        Mode sequences considered (after reachability).
    qps : int
        QPs solved (ProxSuite), or MIP nodes for CPLEX.
    solve_time : float
        Wall time of the solve [s], data construction included (for CPLEX: its solve alone).
    stats : dict
        Further backend-specific counters.
    """

    feasible: bool
    cost: float
    du: np.ndarray
    omega: np.ndarray
    modes: tuple[int, ...]
    sequence: tuple[int, ...]
    states: np.ndarray
    reference: np.ndarray
    backend: str
    status: str
    sequences: int = 0
    qps: int = 0
    solve_time: float = 0.0
    stats: dict = field(default_factory=dict)

    @property
    def optimal(self) -> bool:
        """Whether the search was complete (no time budget ran out): the answer is the optimum."""
        return self.status != "time_limit"

    @property
    def command(self) -> np.ndarray:
        """The wheel speeds to apply now, omega(0|t) [rad/s]."""
        return self.omega[0]


def fallback_command(params: MPCParams, data: TrackingData) -> np.ndarray:
    """The safe command when no sequence is feasible.

    Straight-line wheel speeds (omega_L = omega_R, so the heading and mode stay put) that make
    the first step satisfy Eq. 13 with the smallest speed, or, if no speed in the limits does,
    the speed that violates it least: brake to a standstill when that is safe, otherwise back
    away just enough, or as hard as the limits allow.
    """
    ang = float(mode_angle(data.j0, params.modes))
    lo, hi = params.omega_min, params.omega_max
    # violation_r(s) = e_r . (B_xy [s, s]) - rhs_r = a_r s - rhs_r for every row of the first
    # step, s the common wheel speed; the paper's one row (the leader's) first, alone without guards.
    first = [0] if len(data.rows_rhs) == params.horizon else np.flatnonzero(data.rows_step == 0).tolist()
    c, s_ = math.cos(ang), math.sin(ang)
    slopes = [
        (
            params.r * params.Ts * (float(data.rows_e[r, 0]) * c + float(data.rows_e[r, 1]) * s_),
            float(data.rows_rhs[r]),
        )
        for r in first
    ]
    standstill = lo <= 0 <= hi
    if all(rhs >= 0 for _, rhs in slopes) and standstill:
        return np.array([0.0, 0.0])
    if len(slopes) == 1 or all(rhs >= 0 for _, rhs in slopes):
        a, rhs = slopes[0] if len(slopes) == 1 else (0.0, 0.0)
        if abs(a) < 1e-15:
            s = min(max(0.0, lo), hi)
        else:
            s = rhs / a  # violation zero
            if not lo <= s <= hi:
                s = lo if a > 0 else hi
        return np.array([s, s])
    # Several rows, some broken at standstill: the speed whose worst violation is least (the
    # worst of lines a_r s - rhs_r is convex in s: its minimum over [lo, hi] at a breakpoint).
    cands = {lo, hi, min(max(0.0, lo), hi)}
    for i, (a1, r1) in enumerate(slopes):
        if abs(a1) > 1e-15:
            cands.add(min(max(r1 / a1, lo), hi))
        for a2, r2 in slopes[i + 1 :]:
            if abs(a1 - a2) > 1e-15:
                cands.add(min(max((r1 - r2) / (a1 - a2), lo), hi))
    s = min(sorted(cands), key=lambda v: (max(a * v - r for a, r in slopes), abs(v)))
    return np.array([s, s])


def load_step_kernels(params: MPCParams) -> None:
    """Load (or compile) the per-step kernels of :mod:`platoon.problem.compiled` with the real calls' types.

    Done when a controller is built, not in its first step (a realtime run's first tick).
    """
    h, k_th = params.step_gains
    warm = tracking_data(params, np.zeros(5), np.zeros((params.horizon, 2)))
    compiled().roll(warm.q0, np.zeros((params.horizon, 2)), NO_MODES, h, k_th, params.modes)


class HybridMPC:
    """Hybrid MPC controller: a plain object with ``solve``.

    Parameters
    ----------
    params : MPCParams, optional
        Defaults to Table I.
    backend : {"enumeration", "cplex", "daqp", "brute"}
        Solver; see the module docstring.
    time_budget : float
        Seconds a solve may take (0: no limit); past it the enumeration answers with the best
        sequence found so far (``Solution.status == "time_limit"``).  The MIQP backends run to
        the end whatever it says.
    """

    def __init__(
        self, params: MPCParams | None = None, *, backend: str = "enumeration", time_budget: float = 0.0
    ) -> None:
        if params is None:
            params = MPCParams()
        if not isinstance(params, MPCParams):
            raise TypeError(f"params must be MPCParams, got {type(params).__name__}")
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        if not finite_number(time_budget) or time_budget < 0:
            raise ValueError(f"time_budget must be a number of seconds >= 0, got {time_budget!r}")
        self.params = params
        self.backend = backend
        self.time_budget = float(time_budget)
        self._previous: tuple[int, ...] | None = None
        self._h, self._k_th = params.step_gains
        self._roll = compiled().roll
        load_step_kernels(params)
        self._solver: Backend
        if backend == "cplex":
            from platoon.solvers.cplex import MIQPSolver  # optional dependency

            self._solver = MIQPSolver(params)
        elif backend == "daqp":
            from platoon.solvers.daqp import DAQPSolver  # optional dependency

            self._solver = DAQPSolver(params)
        else:
            # Imported here so that nodes that only need MPCParams do not load ProxSuite.
            from platoon.solvers.enumeration import EnumerationSolver

            self._solver = EnumerationSolver(params, exhaustive=(backend == "brute"))

    def reset(self) -> None:
        """Forget the warm-start history."""
        self._previous = None
        self._solver.reset()

    def solve(
        self,
        state: np.ndarray,
        leader: np.ndarray,
        target: np.ndarray | None = None,
        guards: np.ndarray | None = None,
    ) -> Solution:
        """Solve one step.

        Parameters
        ----------
        state : array_like (5,)
            (x [m], y [m], theta [rad], omega_L(t-1), omega_R(t-1) [rad/s]), any frame.
        leader : array_like (N, 2)
            Predicted leader positions [m] for t+1..t+N in the same frame.
        target : array_like (3,), optional
            The reference of every step, in the same frame (see :func:`tracking_data`).
        guards : array_like (G, 4), optional
            More safety rows ``(k, e_x, e_y, rhs)`` in the same frame (see :func:`tracking_data`).
        """
        t0 = time.perf_counter()
        p = self.params
        data = tracking_data(p, state, leader, target, guards)
        deadline = t0 + self.time_budget if self.time_budget > 0 else None
        raw = self._solver.solve(data, self._previous, deadline)
        elapsed = time.perf_counter() - t0
        if raw.extra.get("solve_time") is not None:
            elapsed = raw.extra["solve_time"]
        N = p.horizon
        if raw.feasible and raw.omega is not None:
            omega = raw.omega
            status = "optimal" if raw.optimal else "time_limit"
            self._previous = raw.sequence
        else:
            omega = np.repeat(fallback_command(p, data)[None], N, axis=0)
            status = "infeasible" if raw.optimal else "time_limit"
            self._previous = None
        fixed = NO_MODES if self._previous is None else np.array(self._previous, dtype=np.int64)
        states, modes_used, du = self._roll(data.q0, omega, fixed, self._h, self._k_th, p.modes)
        seq = tuple(modes_used.tolist())
        stats = {
            "unconstrained_hits": raw.unconstrained_hits,
            "certified_infeasible": raw.certified_infeasible,
            "pruned": raw.pruned,
            "qp_iterations": raw.qp_iterations,
        }
        if raw.extra:
            stats.update({k: v for k, v in raw.extra.items() if k != "solve_time"})
        return Solution(
            feasible=raw.feasible,
            cost=raw.cost if raw.feasible else math.inf,
            du=du,
            omega=omega,
            modes=tuple([(j - 1) % p.modes + 1 for j in seq]),
            sequence=seq,
            states=states,
            reference=data.ref,
            backend=self.backend,
            status=status,
            sequences=raw.sequences,
            qps=raw.qps,
            solve_time=elapsed,
            stats=stats,
        )
