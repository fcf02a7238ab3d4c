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
from dataclasses import dataclass

import numpy as np

try:
    import cplex
except ImportError as exc:  # pragma: no cover - exercised only without the extra
    raise ImportError("the CPLEX backend needs the optional extra: pip install 'platoon[cplex]'") from exc

from platoon.problem.model import MLDStep
from platoon.problem.tracking import TrackingData
from platoon.solvers.mld import build_mld_horizon
from platoon.solvers.result import SequenceResult

__all__ = ["MIQPModel", "MIQPSolver", "build_mld_horizon", "build_model"]


@dataclass
class MIQPModel:
    """A built CPLEX model for one step; ``solve`` times CPLEX's solve alone."""

    cpx: cplex.Cplex
    steps: list[MLDStep]
    u_idx: list[list[int]]
    q_idx: list[list[int]]
    d_idx: list[list[int]]
    build_time: float

    def solve(self, params) -> SequenceResult:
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


def build_model(params, data: TrackingData) -> MIQPModel:
    """Assemble the horizon MIQP from the MLD steps (not timed as the solve)."""
    t0 = time.perf_counter()
    steps = build_mld_horizon(params, data)
    N = params.horizon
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

    names_lb, names_ub, types = [], [], []
    count = 0

    def add(n, lb, ub, typ):
        nonlocal count
        idx = list(range(count, count + n))
        count += n
        names_lb.extend(lb if isinstance(lb, list) else [lb] * n)
        names_ub.extend(ub if isinstance(ub, list) else [ub] * n)
        types.extend([typ] * n)
        return idx

    u_idx, q_idx, d_idx, z_idx = [], [], [], []
    inf = cplex.infinity
    for k in range(N):
        u_idx.append(add(2, -inf, inf, "C"))
        q_idx.append(
            add(
                5,
                [-inf, -inf, -inf, params.omega_min, params.omega_min],
                [inf, inf, inf, params.omega_max, params.omega_max],
                "C",
            )
        )
        nd = len(steps[k].candidates)
        d_idx.append(add(nd, 0.0, 1.0, "B"))
        z_idx.append(add(2 * nd, -inf, inf, "C"))
    cpx.variables.add(lb=names_lb, ub=names_ub, types="".join(types))

    q0 = data.q0
    lin_rows, senses, rhs = [], [], []

    def lin(terms: dict[int, float], sense: str, value: float):
        ind = [i for i, v in terms.items() if v != 0.0]
        lin_rows.append(cplex.SparsePair(ind=ind, val=[terms[i] for i in ind]))
        senses.append(sense)
        rhs.append(float(value))

    for k, st in enumerate(steps):
        prev = None if k == 0 else q_idx[k - 1]

        def add_terms(terms: dict[int, float], idx, coefs, sign: float) -> None:
            for i, coef in zip(idx, coefs):
                if coef != 0.0:
                    terms[i] = terms.get(i, 0.0) + sign * coef

        def state_terms(terms: dict[int, float], coefs, prev: list[int] | None = prev) -> float:
            """Move ``-coefs . q(k)`` to the left side; returns the constant it makes at k = 0."""
            if prev is None:
                return float(coefs @ q0)
            add_terms(terms, prev, coefs, -1.0)
            return 0.0

        # q(k+1) - B1 u - B3 z - A q(k) = 0   (B2 = 0: delta enters through z only)
        for a in range(5):
            terms: dict[int, float] = {q_idx[k][a]: 1.0}
            const = state_terms(terms, st.A[a])
            add_terms(terms, u_idx[k], st.B1[a], -1.0)
            add_terms(terms, z_idx[k], st.B3[a], -1.0)
            lin(terms, "E", const)
        # E2 delta + E3 z - E1 u - E4 q(k) <= E5
        for row in range(len(st.E5)):
            terms = {}
            add_terms(terms, d_idx[k], st.E2[row], 1.0)
            add_terms(terms, z_idx[k], st.E3[row], 1.0)
            add_terms(terms, u_idx[k], st.E1[row], -1.0)
            const = st.E5[row] + state_terms(terms, st.E4[row])
            lin(terms, "L", const)
        # Eq. 13, normalised by d_safe: e_k . p(k+1) <= e_k . p_c(k)
        e = data.e[k]
        lin({q_idx[k][0]: e[0], q_idx[k][1]: e[1]}, "L", float(e @ data.pc[k]))
    cpx.linear_constraints.add(lin_expr=lin_rows, senses="".join(senses), rhs=rhs)

    # Objective (CPLEX minimises c'x + 1/2 x'Hx): sum |xi(k+1) - ref|_Q^2 + |u(k)|_R^2.
    Q, R = params.Q, params.R
    quad, lin_obj, offset = [], [], 0.0
    for k in range(N):
        for a in range(3):
            quad.append((q_idx[k][a], q_idx[k][a], 2.0 * Q[a]))
            lin_obj.append((q_idx[k][a], -2.0 * Q[a] * data.ref[k, a]))
            offset += Q[a] * data.ref[k, a] ** 2
        for b in range(2):
            if R[b] > 0:
                quad.append((u_idx[k][b], u_idx[k][b], 2.0 * R[b]))
    cpx.objective.set_linear(lin_obj)
    cpx.objective.set_quadratic_coefficients(quad)
    cpx.objective.set_offset(offset)
    return MIQPModel(cpx, steps, u_idx, q_idx, d_idx, time.perf_counter() - t0)


class MIQPSolver:
    """CPLEX MIQP backend with the same ``solve(data, previous)`` shape as the enumeration."""

    def __init__(self, params) -> None:
        self.params = params

    def reset(self) -> None:
        """Nothing to forget: every step builds its model afresh."""

    def solve(self, data: TrackingData, previous=None, deadline: float | None = None) -> SequenceResult:
        """Build this step's MIQP, solve it, free it; ``previous`` is not used."""
        model = build_model(self.params, data)
        try:
            return model.solve(self.params)
        finally:
            model.cpx.end()
