"""The MPC's parameters (Table I of the paper, and the solver's tolerances), validated once.

Low in the house so that the config can take its defaults and check names against it.
"""

from __future__ import annotations

import functools
import math
import numbers
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from platoon.problem.model import max_mode_jump, step_gains, unicycle_rates

__all__ = ["BACKENDS", "BACK_OFF", "PREDICTIONS", "SPACINGS", "MPCParams", "finite_number", "one_of"]

BACKENDS = ("enumeration", "cplex", "daqp", "brute")
#: How a follower may drive backwards (``FollowerController(back_off=...)``, ``mpc.back_off``).
BACK_OFF = ("safety", "minimal", "always")
#: How a follower predicts its predecessor over the horizon (``mpc.prediction``).
PREDICTIONS = ("hold", "constant_velocity")
#: Spacing policies (``platoon.spacing``): the paper's constant distance, or a time headway.
SPACINGS = ("constant", "time_gap")
#: Where a follower's reference is (``platoon.reference``): straight behind its predecessor's
#: current position (the paper's), or on the trail the predecessor drove.
REFERENCES = ("direct", "trail")
#: What Eq. 13 guards against (``mpc.avoid``): the predecessor (the paper's), or every robot
#: and obstacle in reach.
AVOID = ("predecessor", "all")


def one_of(values: tuple[str, ...]) -> str:
    """``one of "a", "b", "c"``: the allowed values as an error message names them."""
    return "one of " + ", ".join(f'"{v}"' for v in values)


def finite_number(v: object) -> bool:
    """Whether ``v`` is a real, finite number (not a bool)."""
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
            if not finite_number(v) or v <= 0:
                raise ValueError(f"{name} must be a positive finite number, got {v!r}")
        if not finite_number(self.cell_margin) or not 0 <= self.cell_margin < math.pi / (4 * self.modes):
            raise ValueError(f"cell_margin must be in [0, pi/(4L)), got {self.cell_margin!r}")
        for name in ("eps", "margin", "headway"):
            v = getattr(self, name)
            if not finite_number(v) or v < 0:
                raise ValueError(f"{name} must be a non-negative finite number, got {v!r}")
        for name, least in (("modes", 3), ("horizon", 1), ("qp_max_iter", 1)):
            v = getattr(self, name)
            if not isinstance(v, numbers.Integral) or isinstance(v, bool) or v < least:
                raise ValueError(f"{name} must be an integer >= {least}, got {v!r}")
        for name in ("omega_min", "omega_max"):
            if not finite_number(getattr(self, name)):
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
            if len(vals) != size or not all(finite_number(x) for x in vals):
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

    def desired_distance(self, omega_prev: Sequence[float] | np.ndarray) -> float:
        """d_des [m] of a step whose last command was ``omega_prev`` = (omega_L, omega_R) [rad/s]."""
        v = max(0.0, unicycle_rates(self.r, self.l, float(omega_prev[0]), float(omega_prev[1]))[0])
        return self.d_safe + self.margin + self.eps + self.headway * v

    @functools.cached_property
    def weights_sqrt(self) -> tuple[float, float, float, float, float]:
        """Square roots of (Q_x, Q_y, Q_theta, R_L, R_R): the weights of the least-squares cost."""
        return tuple(math.sqrt(v) for v in (*self.Q, *self.R))  # type: ignore[return-value]

    @property
    def step_gains(self) -> tuple[float, float]:
        """(h, k) of one step: h (omega_L + omega_R) [m] forward, k (omega_R - omega_L) [rad] turned."""
        return step_gains(self.r, self.l, self.Ts)

    @property
    def max_mode_jump(self) -> int:
        """Largest mode-index change in one step (exact, from the wheel limits)."""
        return max_mode_jump(self.modes, self.Ts, self.r, self.l, self.omega_min, self.omega_max)

    @property
    def max_sequences(self) -> int:
        """Mode sequences per step before the interval test: (2m+1)^(N-1)."""
        return (2 * self.max_mode_jump + 1) ** (self.horizon - 1)
