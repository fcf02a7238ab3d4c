"""The hybrid MPC of Akiba, Zanma and Ishida (2010): parameters, solution and controller.

``HybridMPC(params).solve(state, leader)`` returns the optimum of Eqs. 8-13 over every mode
sequence.  Backends (one adapter each): ``"enumeration"`` (default; exact, ProxSuite QPs, see
:mod:`platoon.solvers.enumeration`), ``"cplex"`` (the MLD form as one MIQP, the paper's method, see
:mod:`platoon.solvers.cplex`), ``"daqp"`` (the same MIQP on DAQP's open-source branch and bound, see
:mod:`platoon.solvers.daqp`) and ``"brute"`` (every sequence, no pruning; for tests).
"""

from __future__ import annotations

import functools
import math
import numbers
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from platoon.control.model import max_mode_jump
from platoon.control.tracking import TrackingData, compiled, tracking_data

if TYPE_CHECKING:
    from platoon.solvers.result import Backend

__all__ = [
    "MPCParams",
    "Solution",
    "HybridMPC",
    "BACKENDS",
    "fallback_command",
    "Resimulated",
    "resimulate",
    "trajectory_cost",
    "predict",
]

BACKENDS = ("enumeration", "cplex", "daqp", "brute")


def _is_number(v) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(float(v))


@dataclass(frozen=True)
class MPCParams:
    """Parameters of the hybrid MPC; defaults are Table I with N = 2, R = 5e-5 I (docs/design.md).

    Parameters
    ----------
    r : float
        Wheel radius [m].
    l : float
        Distance between the wheels [m].
    Ts : float
        Sampling time [s].
    modes : int
        Number of PWA modes L (at least 3).
    horizon : int
        Prediction horizon N (at least 1).
    d_safe : float
        Safe distance [m] (> 0).
    eps : float
        Margin epsilon [m] (>= 0) added to d_safe for the reference point.
    margin : float
        Measurement margin [m] (>= 0) on Eq. 13: the safety point sits d_safe + margin behind
        the predicted predecessor, so an estimate off by up to ``margin`` still keeps the true
        gap at d_safe.  0 is the paper's loop.
    headway : float
        Time gap h [s] (>= 0) of the spacing policy: the desired distance is
        d_safe + margin + eps + h v, v = r/2 (omega_L + omega_R) of the last command (clipped at
        >= 0, held over the horizon).  0 is the paper's constant spacing.
    Q : tuple of 3 floats
        State weights on (x, y, theta) [1/m^2, 1/m^2, 1/rad^2], non-negative.
    R : tuple of 2 floats
        Input-change weights on (u_L, u_R) [s^2/rad^2], non-negative.
    omega_min, omega_max : float
        Wheel-speed limits [rad/s], omega_min < omega_max.
    qp_eps_abs : float
        ProxSuite absolute tolerance, on the internally scaled QP.
    qp_max_iter : int
        ProxSuite iteration cap per QP (bounds the work on an infeasible sequence).
    feas_tol : float
        Tolerance [m, rad, rad/s] when checking a candidate against the constraints.
    cell_margin : float
        How far [rad] inside its mode's cell a predicted heading theta(k), k >= 1, must stay.
        The cells are half-open, [lo, hi): a QP over one mode sequence can only hold theta(k)
        in the closed cell, and an optimum on an edge is, for the plant, in the next mode,
        where its cost is another.  1e-5 rad is well above every backend's constraint accuracy
        (the enumeration's ~1e-12 rad after its polish; CPLEX's and DAQP's feasibility
        tolerances, 1e-6, which a smaller margin lets a heading cross) and far below anything
        physical (10 um of lateral offset at 1 m).
    """

    r: float = 0.0205
    l: float = 0.053
    Ts: float = 0.11
    modes: int = 8
    horizon: int = 2
    d_safe: float = 0.15
    eps: float = 0.006
    margin: float = 0.0
    headway: float = 0.0
    Q: tuple[float, float, float] = (1.0, 1.0, 0.1)
    R: tuple[float, float] = (5e-5, 5e-5)
    omega_min: float = -2 * math.pi
    omega_max: float = 2 * math.pi
    qp_eps_abs: float = 1e-9
    qp_max_iter: int = 1000
    feas_tol: float = 1e-9
    cell_margin: float = 1e-5

    def __post_init__(self) -> None:
        positive = ("r", "l", "Ts", "d_safe", "qp_eps_abs", "feas_tol")
        for name in positive:
            v = getattr(self, name)
            if not _is_number(v) or v <= 0:
                raise ValueError(f"{name} must be a positive finite number, got {v!r}")
        if not _is_number(self.cell_margin) or not 0 <= self.cell_margin < math.pi / (4 * self.modes):
            raise ValueError(f"cell_margin must be in [0, pi/(4L)), got {self.cell_margin!r}")
        for name in ("eps", "margin", "headway"):
            v = getattr(self, name)
            if not _is_number(v) or v < 0:
                raise ValueError(f"{name} must be a non-negative finite number, got {v!r}")
        for name, least in (("modes", 3), ("horizon", 1), ("qp_max_iter", 1)):
            v = getattr(self, name)
            if not isinstance(v, numbers.Integral) or isinstance(v, bool) or v < least:
                raise ValueError(f"{name} must be an integer >= {least}, got {v!r}")
        for name in ("omega_min", "omega_max"):
            if not _is_number(getattr(self, name)):
                raise ValueError(f"{name} must be a finite number, got {getattr(self, name)!r}")
        if self.omega_min >= self.omega_max:
            raise ValueError(
                f"omega_min must be below omega_max, got {self.omega_min!r} >= {self.omega_max!r}"
            )
        for name, size in (("Q", 3), ("R", 2)):
            v = getattr(self, name)
            try:
                vals = tuple(v)
            except TypeError:
                raise ValueError(f"{name} must be a sequence of {size} numbers, got {v!r}") from None
            if len(vals) != size or not all(_is_number(x) for x in vals):
                raise ValueError(f"{name} must be a sequence of {size} finite numbers, got {v!r}")
            if any(x < 0 for x in vals):
                raise ValueError(f"{name} weights must be non-negative, got {v!r}")
            object.__setattr__(self, name, tuple(float(x) for x in vals))
        if self.Q[0] <= 0 or self.Q[1] <= 0:
            # With a zero position weight the QPs lose strict convexity and the optimum is a set.
            raise ValueError(f"Q weights on x and y must be positive, got {self.Q!r}")
        if self.Q[2] == 0 and self.R == (0.0, 0.0):
            # The position rows see only omega_L + omega_R: without the heading row or an input
            # weight nothing prices the turn, the QPs are singular and their optimum a set.
            raise ValueError(
                "Q_theta = 0 with R = 0 leaves the turn (omega_R - omega_L) unpriced; "
                "give Q_theta > 0 or an R weight > 0"
            )

    @property
    def safe_distance(self) -> float:
        """The distance Eq. 13 keeps from the predicted predecessor: d_safe + margin [m]."""
        return self.d_safe + self.margin

    def desired_distance(self, omega_prev) -> float:
        """d_des [m] of a step whose last command was ``omega_prev`` = (omega_L, omega_R) [rad/s]."""
        v = max(0.0, 0.5 * self.r * (float(omega_prev[0]) + float(omega_prev[1])))
        return self.d_safe + self.margin + self.eps + self.headway * v

    @functools.cached_property
    def weights_sqrt(self) -> tuple[float, float, float, float, float]:
        """Square roots of (Q_x, Q_y, Q_theta, R_L, R_R): the weights of the least-squares cost."""
        return tuple(math.sqrt(v) for v in (*self.Q, *self.R))  # type: ignore[return-value]

    @property
    def max_mode_jump(self) -> int:
        """Largest mode-index change in one step (exact, from the wheel limits)."""
        return max_mode_jump(self.modes, self.Ts, self.r, self.l, self.omega_min, self.omega_max)

    @property
    def max_sequences(self) -> int:
        """Mode sequences per step before the interval test: (2m+1)^(N-1)."""
        return (2 * self.max_mode_jump + 1) ** (self.horizon - 1)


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


def predict(
    params: MPCParams, q0: np.ndarray, omega: np.ndarray, sequence: tuple[int, ...] | None = None
) -> tuple[np.ndarray, tuple[int, ...]]:
    """Roll the PWA model forward; returns the states (N+1, 3) and the extended modes used.

    Without ``sequence`` each step's mode is the one holding its heading; with it (an optimal
    sequence, whose headings may sit on a region's closed edge) those modes are used.
    """
    omega = np.ascontiguousarray(omega, dtype=float)
    fixed = _NO_MODES if sequence is None else np.asarray(sequence, dtype=np.int64)
    states, seq, _ = compiled().roll(
        np.ascontiguousarray(q0, dtype=float),
        omega,
        fixed,
        0.5 * params.r * params.Ts,
        params.r / params.l * params.Ts,
        params.modes,
    )
    return states, tuple(seq.tolist())


_NO_MODES = np.zeros(0, dtype=np.int64)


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


def fallback_command(params: MPCParams, data: TrackingData) -> np.ndarray:
    """The safe command when no sequence is feasible.

    Straight-line wheel speeds (omega_L = omega_R, so the heading and mode stay put) that make
    the first step satisfy Eq. 13 with the smallest speed, or, if no speed in the limits does,
    the speed that violates it least: brake to a standstill when that is safe, otherwise back
    away just enough, or as hard as the limits allow.
    """
    ang = (2.0 * math.pi * data.j0 - params.modes * math.pi) / params.modes
    # violation(s) = e0 . (B_xy [s, s]) - rhs0 = a * s - rhs0, with s the common wheel speed.
    ex, ey = data.e[0].tolist()
    a = params.r * params.Ts * (ex * math.cos(ang) + ey * math.sin(ang))
    rhs = float(data.safety_rhs[0])
    lo, hi = params.omega_min, params.omega_max
    if rhs >= 0 and lo <= 0 <= hi:
        s = 0.0
    elif abs(a) < 1e-15:
        s = min(max(0.0, lo), hi)
    else:
        s = rhs / a  # violation zero
        if not lo <= s <= hi:
            s = lo if a > 0 else hi
    return np.array([s, s])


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
        if not _is_number(time_budget) or time_budget < 0:
            raise ValueError(f"time_budget must be a number of seconds >= 0, got {time_budget!r}")
        self.params = params
        self.backend = backend
        self.time_budget = float(time_budget)
        self._previous: tuple[int, ...] | None = None
        self._h = 0.5 * params.r * params.Ts
        self._k_th = params.r / params.l * params.Ts
        # Load the compiled kernels now, not in the first step (a realtime run's first tick).
        self._roll = compiled().roll
        warm = tracking_data(params, np.zeros(5), np.zeros((params.horizon, 2)))
        compiled().roll(warm.q0, np.zeros((params.horizon, 2)), _NO_MODES, self._h, self._k_th, params.modes)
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

    def solve(self, state, leader) -> Solution:
        """Solve one step.

        Parameters
        ----------
        state : array_like (5,)
            (x [m], y [m], theta [rad], omega_L(t-1), omega_R(t-1) [rad/s]), any frame.
        leader : array_like (N, 2)
            Predicted leader positions [m] for t+1..t+N in the same frame.
        """
        t0 = time.perf_counter()
        p = self.params
        data = tracking_data(p, state, leader)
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
        fixed = _NO_MODES if self._previous is None else np.array(self._previous, dtype=np.int64)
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
            modes=tuple((j - 1) % p.modes + 1 for j in seq),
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
