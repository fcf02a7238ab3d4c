"""One mode sequence's QP on ProxSuite: warm-started workspaces, a KKT polish and a phase 1.

For a fixed mode sequence the tracking problem is a small dense convex QP in the stacked wheel
speeds ``w`` (2N variables): ``min cc - 2 b'w + w'Gw`` s.t. ``lo <= C w <= hi`` (heading cells,
safety half-planes) and the wheel box.  :class:`SequenceQP` solves it the way the enumeration
needs: one ProxSuite workspace (``init`` once, then ``update`` and a warm start from the last
answer, since the sequences one step tries are alike); a QP that has not converged after a few
iterations is settled by a phase-1 QP instead of running to ``max_iter``; the answer is polished
on its active set.  Each answer leaves its row multipliers (bounds for other sequences), each
infeasible verdict its phase-1 row weights (a certificate to try on others).
"""

from __future__ import annotations

import importlib
import math
import sys
import time
import types
import warnings
from typing import Any, NamedTuple

import numpy as np

from platoon.solvers.dense import matvec, polish, quad_cost

__all__ = ["INF", "QPAnswer", "SequenceQP", "proxsuite_build"]


def _import_generic_proxsuite() -> types.ModuleType:
    """ProxSuite with its generic (SSE2) build loaded, whatever the CPU offers.

    ``import proxsuite`` picks its AVX-512, AVX2 or generic extension by the CPU (its
    ``instructionset`` check), and the vectorised builds sum in an order that depends on the
    packet width and on how the arrays happen to be aligned: the same QP's answer then differs
    in its last bits between machines, and between two runs of one machine.  The generic build
    is as fast on these 4-16 variable QPs (docs/benchmarks.md) and gives the same bits on every
    x86-64 CPU.  The check is the package's only switch, so it is answered for the import.
    """
    module = sys.modules.get("proxsuite")
    if module is None:
        check = types.ModuleType("proxsuite.instructionset")
        check.has_AVX512F = check.has_AVX2 = lambda: False  # type: ignore[attr-defined]
        sys.modules[check.__name__] = check
        try:
            module = importlib.import_module("proxsuite")
        finally:
            del sys.modules[check.__name__]
        if getattr(module, "instructionset", None) is check:
            delattr(module, "instructionset")  # a later import finds the real one
    if proxsuite_build(module) != "generic":
        warnings.warn(
            "ProxSuite was imported before platoon with its vectorised build: the solver's "
            "answers may differ in their last bits on another CPU",
            RuntimeWarning,
            stacklevel=2,
        )
    return module


def proxsuite_build(module: types.ModuleType | None = None) -> str:
    """Which of ProxSuite's builds is loaded: "generic", "avx2" or "avx512"."""
    name = getattr(getattr(module or proxsuite, "_submodule", None), "__name__", "")
    return next((b for b in ("avx512", "avx2") if name.endswith("_" + b)), "generic")


proxsuite = _import_generic_proxsuite()
_QP = proxsuite.proxqp.dense.QP
_SOLVED = proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED
_WARM = proxsuite.proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
#: What stands for "no bound" in a constraint row.
INF = 1e20
# Feasible sequence QPs converge in a handful of ProxSuite iterations; one that has not after
# this many is settled by the phase-1 QP below, which is cheap whether feasible or not, instead
# of letting ProxSuite grind to max_iter on an infeasible one.
_QUICK_ITER = 20
# ... and as many inner iterations each: ProxSuite's max_iter counts outer iterations, whose
# inner loops may run 1500 each (max_iter_in), so a warm start that went astray ran 9049
# iterations (52 ms) before it gave up.  Capped, such a QP goes to its phase 1 after about 200.
_QUICK_ITER_IN = 10
# Phase-1 verdict: the least worst-case violation [m, rad] a sequence needs to be feasible.
_PHASE1_TOL = 1e-7


class QPAnswer(NamedTuple):
    """One sequence QP's answer."""

    #: the optimal wheel-speed sequence (2N,) [rad/s]; None: infeasible, or not settled in time
    w: np.ndarray | None
    #: J of Eq. 8 at ``w``, constants included; inf without one
    cost: float
    #: ProxSuite's iterations, all its solves of this QP together
    iterations: int


class SequenceQP:
    """ProxSuite QPs of the mode sequences of one horizon.

    Parameters
    ----------
    params : MPCParams
        Wheel limits, tolerances and the horizon (2N variables, 2N - 1 constraint rows).
    exhaustive : bool
        Solve every QP from a cold start and keep no workspace (the brute-force backend).
    """

    def __init__(self, params, *, exhaustive: bool = False) -> None:
        self.params = params
        self.exhaustive = exhaustive
        N = params.horizon
        self._n = 2 * N
        self._n_in = 2 * N - 1  # the paper's rows; a step guarding against more has more
        self._lo = np.full(self._n, params.omega_min, dtype=float)
        self._hi = np.full(self._n, params.omega_max, dtype=float)
        self._shared: Any = None  # the warm-started workspace
        self._p1: Any = None  # the phase 1's, likewise
        self._new_step = True
        #: Whether the last solve gave up for want of time (its None answer is no verdict).
        self.timed_out = False
        #: Multipliers of the C rows at the last solved QP, in the unscaled cost's units
        #: (positive: an upper bound active, negative: a lower one); None after an infeasible one.
        self.last_duals: np.ndarray | None = None
        #: After an infeasible QP: row weights y (positive: upper bound, negative: lower) of its
        #: phase 1, a Farkas-style certificate to try on other sequences; else None.
        self.last_farkas: np.ndarray | None = None

    def reset(self) -> None:
        """Forget the warm starts."""
        self._shared = None
        self._p1 = None

    def begin_step(self) -> None:
        """A new MPC step: its first QP re-equilibrates the workspace (its data differ)."""
        self._new_step = True

    def _new_qp(self, max_iter: int, *, quick: bool = False) -> Any:
        qp = _QP(self._n, 0, self._n_in, True)
        st = qp.settings
        st.eps_abs = self.params.qp_eps_abs
        st.eps_rel = 0.0
        st.max_iter = max_iter
        if quick:
            st.max_iter_in = _QUICK_ITER_IN
        st.verbose = False
        return qp

    def solve(
        self,
        seq: np.ndarray,
        G: np.ndarray,
        b: np.ndarray,
        cc: float,
        C: np.ndarray,
        lo: np.ndarray,
        hi: np.ndarray,
        deadline: float | None = None,
    ) -> QPAnswer:
        """Solve one sequence's QP (``seq``: its mode offsets, for the record).

        Returns a :class:`QPAnswer`: the wheel speeds w (None when infeasible or not settled), J of
        Eq. 8 at w (inf without one), and ProxSuite's iterations.

        The cost is scaled so the Hessian's largest diagonal entry is 2 (B's entries are near
        1e-3, so the raw Hessian is near 1e-6 and tolerances would be meaningless); the rows of
        C are already unit vectors, so the residuals are in metres and radians.

        ``deadline`` (``time.perf_counter()`` [s]): a QP that has not converged quickly is given
        up when no time is left for its phase 1 and full solve (then :attr:`timed_out` is
        True and the answer None says nothing about the sequence), and its full solve gets no
        more iterations than the time left allows.
        """
        self.timed_out = False
        started = time.perf_counter()
        scale = 1.0 / max(float(G.diagonal().max()), 1e-300)
        H = (2.0 * scale) * G
        g = (-2.0 * scale) * b
        self.last_duals = None
        self.last_farkas = None
        qp = self._shared
        if len(C) != self._n_in:  # another number of safety rows: a workspace of that size
            self._n_in, qp = len(C), None
        if qp is None or self.exhaustive:
            qp = self._new_qp(_QUICK_ITER, quick=True)
            qp.init(H, g, None, None, C, lo, hi, self._lo, self._hi)
            if not self.exhaustive:
                self._shared = qp
        else:
            # One workspace for all sequences, started from the last answer: sequences alike
            # have answers alike (upkie-style: init once, update and solve afterwards).
            # The preconditioner is the step's first sequence's: sequences of one step are
            # alike, and re-equilibrating each costs a tenth of the solve (answers unchanged:
            # they are polished on their active set below).
            qp.update(H=H, g=g, C=C, l=lo, u=hi, update_preconditioner=self._new_step)
            self._new_step = False
            qp.settings.initial_guess = _WARM
        qp.solve()
        info = qp.results.info
        iters = int(info.iter)
        if info.status != _SOLVED:
            # Not converged quickly: settle feasibility first, then solve on a fresh workspace
            # (one that stopped at max_iter does not recover on a re-solve).
            self._shared = None
            max_iter = self.params.qp_max_iter
            if deadline is not None:
                # Seconds per iteration as this QP ran them; the phase 1 costs about as much.
                per_iter = (time.perf_counter() - started) / max(iters, 1)
                max_iter = min(max_iter, int((deadline - time.perf_counter()) / per_iter) - iters)
                if max_iter < 1:
                    self.timed_out = True
                    return QPAnswer(None, math.inf, iters)
            feasible, self.last_farkas = self._phase1(C, lo, hi)
            if not feasible:
                return QPAnswer(None, math.inf, iters)
            self.last_farkas = None
            qp = self._new_qp(max_iter)
            qp.settings.eps_primal_inf = 1e-30  # feasibility is settled
            qp.init(H, g, None, None, C, lo, hi, self._lo, self._hi)
            qp.solve()
            info = qp.results.info
            iters += int(info.iter)
            if info.status != _SOLVED:
                self.timed_out = max_iter < self.params.qp_max_iter
                return QPAnswer(None, math.inf, iters)
        z = np.ascontiguousarray(qp.results.z)
        # ProxSuite's stationarity reads H x + g + C'z + box terms = 0 on the scaled cost.
        self.last_duals = z[: len(C)] / scale
        x = np.clip(qp.results.x, self._lo, self._hi)
        # Only the active set is read off ProxSuite's answer: the polished point's bits are the
        # same on every CPU (platoon.solvers.dense).
        x, _ = polish(x, z, G, b, C, lo, hi, self._lo, self._hi, self.params.feas_tol)
        return QPAnswer(x, quad_cost(cc, b, G, x), iters)

    def _phase1(self, C, lo, hi) -> tuple[bool, np.ndarray]:
        """Whether ``lo <= C w <= hi`` has a solution in the wheel box, and the row weights.

        Solves min t + 1e-6/2 |(w, t)|^2 s.t. C w - t <= hi, C w + t >= lo, t >= 0: always
        feasible and well conditioned, so ProxSuite converges fast; the linear term makes t
        exactly 0 when the constraints can be met (the small uniform regularisation cannot pay
        for a violation).  The verdict is read off the returned point's true violation.  The
        multipliers of the rows (signed per :attr:`last_farkas`) weigh the rows that cannot be
        met together: a candidate certificate of infeasibility, checked by whoever uses it.
        """
        n = self._n
        fin_hi = hi < INF / 2
        fin_lo = lo > -INF / 2
        A = np.vstack(
            [
                np.hstack([C[fin_hi], -np.ones((int(fin_hi.sum()), 1))]),
                np.hstack([-C[fin_lo], -np.ones((int(fin_lo.sum()), 1))]),
            ]
        )
        ub = np.concatenate([hi[fin_hi], -lo[fin_lo]])
        H = np.eye(n + 1) * 1e-6
        gvec = np.zeros(n + 1)
        gvec[n] = 1.0
        qp = _QP(n + 1, 0, len(A), True)
        qp.settings.eps_abs = 1e-10
        qp.settings.eps_rel = 0.0
        qp.settings.max_iter = 200
        # Phase 1 is feasible by construction: switch ProxSuite's infeasibility test off, as
        # it misfires on these rows (docs/design.md: a feasible QP reported PRIMAL_INFEASIBLE).
        qp.settings.eps_primal_inf = 1e-30
        qp.settings.eps_dual_inf = 1e-30
        qp.settings.verbose = False
        qp.init(
            H,
            gvec,
            None,
            None,
            A,
            np.full(len(A), -INF),
            ub,
            np.append(self._lo, 0.0),
            np.append(self._hi, INF),
        )
        qp.solve()
        w = np.clip(qp.results.x[:n], self._lo, self._hi)
        cw = np.empty(len(C))
        matvec(C, w, cw)
        viol = max(float(np.max(cw - hi)), float(np.max(lo - cw)), 0.0)
        z = np.maximum(qp.results.z[: len(A)], 0.0)
        y = np.zeros(len(C))
        n_hi = int(fin_hi.sum())
        y[fin_hi] += z[:n_hi]
        y[fin_lo] -= z[n_hi:]
        return viol <= _PHASE1_TOL, y
