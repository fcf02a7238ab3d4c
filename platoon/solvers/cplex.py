"""The paper's method as a backend: the MLD form (Eqs. 1, 2, 7, 10-13) as one MIQP in CPLEX.

CPLEX Community Edition (PyPI ``cplex``) is an optional dependency: importing this module
without it raises ImportError with the install hint.  One setting serves as oracle and as
benchmark baseline (docs/design.md): relative MIP gap 1e-9, absolute gap 1e-12, integrality tolerance
0, one thread (the enumeration is single-threaded too; CPLEX's own threads would only contend
for this 2-core machine).

Variables, per step k = 0..N-1: u(k) (2, free), q(k+1) (5; its wheel part is omega(k), boxed:
Eq. 12), delta(k) (binary, one per candidate mode) and z(k) (2 per candidate).  Candidates at
step k are the extended modes reachable from the measured one in k steps (docs/design.md), so the
regions are the unwrapped ones of the PWA model, exactly as in the enumeration.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

try:
    import cplex
except ImportError as exc:  # pragma: no cover - exercised only without the extra
    raise ImportError("the CPLEX backend needs the optional extra: pip install 'platoon[cplex]'") from exc

from platoon.problem.model import MLDStep
from platoon.problem.params import MPCParams
from platoon.problem.tracking import TrackingData, guards_at
from platoon.solvers.mld import build_mld_horizon
from platoon.solvers.result import SequenceResult

__all__ = ["MIQPModel", "MIQPSolver", "build_model"]


@dataclass
class MIQPModel:
    """A built CPLEX model for one step; ``solve`` times CPLEX's solve alone."""

    cpx: cplex.Cplex
    steps: list[MLDStep]
    u_idx: list[list[int]]
    q_idx: list[list[int]]
    d_idx: list[list[int]]
    build_time: float

    def solve(self, params: MPCParams) -> SequenceResult:
        """Solve the built model; the result's ``solve_time`` is CPLEX's solve call alone [s]."""
        t0 = time.perf_counter()
        self.cpx.solve()
        solve_time = time.perf_counter() - t0
        sol = self.cpx.solution
        status = sol.get_status()
        # 115, "integer optimal with unscaled infeasibilities": optimal, with a residual above
        # CPLEX's tolerance only before its own scaling; still its answer.
        ok = status in (
            sol.status.MIP_optimal,
            sol.status.optimal_tolerance,
            sol.status.MIP_optimal_infeasible,
        )
        res = SequenceResult(False, math.inf, None, None, sequences=0)
        res.extra = {
            "solve_time": solve_time,
            "build_time": self.build_time,
            "cplex_status": sol.get_status_string(),
            "nodes": int(sol.progress.get_num_nodes_processed()),
        }
        res.qps = res.extra["nodes"]
        if not ok:
            return res
        vals = np.array(sol.get_values())
        N = params.horizon
        omega = np.array([vals[self.q_idx[k][3:5]] for k in range(N)])
        seq = []
        for k in range(N):
            d = vals[self.d_idx[k]]
            seq.append(self.steps[k].candidates[int(np.argmax(d))])
        res.feasible = True
        res.cost = float(sol.get_objective_value())
        res.omega = omega
        res.sequence = tuple(seq)
        return res


def build_model(params: MPCParams, data: TrackingData) -> MIQPModel:
    """Assemble the horizon MIQP from the MLD steps (not timed as the solve)."""
    t0 = time.perf_counter()
    steps = build_mld_horizon(params, data)
    cpx = _quiet_cplex()
    idx = _variables(cpx, params, steps)
    _constraints(cpx, steps, data, idx)
    _objective(cpx, params, data, idx)
    return MIQPModel(cpx, steps, idx.u, idx.q, idx.d, time.perf_counter() - t0)


def _quiet_cplex() -> cplex.Cplex:
    """A CPLEX problem that prints nothing, on one thread, with gaps tight enough to be exact."""
    cpx = cplex.Cplex()
    cpx.set_log_stream(None)
    cpx.set_results_stream(None)
    cpx.set_warning_stream(None)
    cpx.set_error_stream(None)
    prm = cpx.parameters
    prm.threads.set(1)
    prm.mip.tolerances.mipgap.set(1e-9)
    prm.mip.tolerances.absmipgap.set(1e-12)
    prm.mip.tolerances.integrality.set(0.0)
    cpx.objective.set_sense(cpx.objective.sense.minimize)
    return cpx


@dataclass
class _Index:
    """Column indices of each step's variables: u(k) (2), q(k+1) (5), delta (per mode), z (2 per mode)."""

    u: list[list[int]] = field(default_factory=list)
    q: list[list[int]] = field(default_factory=list)
    d: list[list[int]] = field(default_factory=list)
    z: list[list[int]] = field(default_factory=list)


def _variables(cpx: cplex.Cplex, params: MPCParams, steps: list[MLDStep]) -> _Index:
    """Add every step's variables with their bounds (q's wheel speeds within Eq. 12)."""
    lbs: list[float] = []
    ubs: list[float] = []
    types: list[str] = []

    def add(lb: list[float], ub: list[float], typ: str) -> list[int]:
        first = len(lbs)
        lbs.extend(lb)
        ubs.extend(ub)
        types.extend([typ] * len(lb))
        return list(range(first, len(lbs)))

    idx, inf = _Index(), cplex.infinity
    w_lo, w_hi = params.omega_min, params.omega_max
    for st in steps:
        nd = len(st.candidates)
        idx.u.append(add([-inf] * 2, [inf] * 2, "C"))
        idx.q.append(add([-inf, -inf, -inf, w_lo, w_lo], [inf, inf, inf, w_hi, w_hi], "C"))
        idx.d.append(add([0.0] * nd, [1.0] * nd, "B"))
        idx.z.append(add([-inf] * (2 * nd), [inf] * (2 * nd), "C"))
    cpx.variables.add(lb=lbs, ub=ubs, types="".join(types))
    return idx


def _add_terms(terms: dict[int, float], idx: list[int], coefs, sign: float) -> None:
    """``terms += sign * coefs`` on the columns ``idx`` (zeros left out)."""
    for i, coef in zip(idx, coefs):
        if coef != 0.0:
            terms[i] = terms.get(i, 0.0) + sign * coef


def _constraints(cpx: cplex.Cplex, steps: list[MLDStep], data: TrackingData, idx: _Index) -> None:
    """The MLD dynamics and inequalities of every step (Eqs. 1-2, 7), and Eq. 13."""
    rows, senses, rhs = [], [], []

    def lin(terms: dict[int, float], sense: str, value: float) -> None:
        ind = [i for i, v in terms.items() if v != 0.0]
        rows.append(cplex.SparsePair(ind=ind, val=[terms[i] for i in ind]))
        senses.append(sense)
        rhs.append(float(value))

    for k, st in enumerate(steps):
        prev = None if k == 0 else idx.q[k - 1]

        def state_terms(terms: dict[int, float], coefs: np.ndarray, prev: list[int] | None = prev) -> float:
            """Move ``-coefs . q(k)`` to the left side; returns the constant it makes at k = 0."""
            if prev is None:
                return float(coefs @ data.q0)
            _add_terms(terms, prev, coefs, -1.0)
            return 0.0

        # q(k+1) - B1 u - B3 z - A q(k) = 0   (B2 = 0: delta enters through z only)
        for a in range(5):
            terms: dict[int, float] = {idx.q[k][a]: 1.0}
            const = state_terms(terms, st.A[a])
            _add_terms(terms, idx.u[k], st.B1[a], -1.0)
            _add_terms(terms, idx.z[k], st.B3[a], -1.0)
            lin(terms, "E", const)
        # E2 delta + E3 z - E1 u - E4 q(k) <= E5
        for row in range(len(st.E5)):
            terms = {}
            _add_terms(terms, idx.d[k], st.E2[row], 1.0)
            _add_terms(terms, idx.z[k], st.E3[row], 1.0)
            _add_terms(terms, idx.u[k], st.E1[row], -1.0)
            lin(terms, "L", st.E5[row] + state_terms(terms, st.E4[row]))
        # Eq. 13: e_k . p(k+1) <= e_k . p_c(k); then the step's other guards (mpc.avoid = "all")
        for e, bound in [(data.e[k], float(data.e[k] @ data.pc[k])), *guards_at(data, k)]:
            lin({idx.q[k][0]: e[0], idx.q[k][1]: e[1]}, "L", bound)
    cpx.linear_constraints.add(lin_expr=rows, senses="".join(senses), rhs=rhs)


def _objective(cpx: cplex.Cplex, params: MPCParams, data: TrackingData, idx: _Index) -> None:
    """Eq. 8 as CPLEX takes it (c'x + 1/2 x'Hx + offset): sum |xi(k+1) - ref|_Q^2 + |u(k)|_R^2."""
    Q, R = params.Q, params.R
    quad, lin_obj, offset = [], [], 0.0
    for k in range(params.horizon):
        for a in range(3):
            quad.append((idx.q[k][a], idx.q[k][a], 2.0 * Q[a]))
            lin_obj.append((idx.q[k][a], -2.0 * Q[a] * data.ref[k, a]))
            offset += Q[a] * data.ref[k, a] ** 2
        for b in range(2):
            if R[b] > 0:
                quad.append((idx.u[k][b], idx.u[k][b], 2.0 * R[b]))
    cpx.objective.set_linear(lin_obj)
    cpx.objective.set_quadratic_coefficients(quad)
    cpx.objective.set_offset(offset)


class MIQPSolver:
    """CPLEX MIQP backend with the same ``solve(data, previous)`` shape as the enumeration."""

    def __init__(self, params: MPCParams) -> None:
        self.params = params

    def reset(self) -> None:
        """Nothing to forget: every step builds its model afresh."""

    def solve(
        self, data: TrackingData, previous: tuple[int, ...] | None = None, deadline: float | None = None
    ) -> SequenceResult:
        """Build this step's MIQP, solve it, free it; ``previous`` is not used."""
        model = build_model(self.params, data)
        try:
            return model.solve(self.params)
        finally:
            model.cpx.end()
