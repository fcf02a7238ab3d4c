"""DAQP's branch and bound as a backend: the MLD form (Eqs. 1, 2, 7, 10-13) as one MIQP.

DAQP (PyPI ``daqp``, an open-source dual active-set solver) takes binary constraints directly:
a bound with sense 16 must hold at one of its two ends.  It is the peer a user would pick for a
small MIQP: no licence, and fast at short horizons.  An optional dependency, like CPLEX.

The problem is the one the CPLEX backend builds (:func:`platoon.solvers.mld.build_mld_horizon`,
the same cells and ``cell_margin``), per step k: u(k) (2), q(k+1) (5; its wheel part boxed:
Eq. 12), delta(k) (binary, one per candidate mode) and z(k) (2 per candidate).  DAQP wants a
positive definite Hessian, and this one is singular (z, the wheel speeds, u when R = 0 carry no
curvature of their own).  Two terms make it definite:

* ``c * sum delta (delta - 1)`` on the binaries, zero at every binary point: exact;
* a ridge ``rho |x|^2`` on the continuous variables, with rho = 1e-7.  Its bias on the optimum is
  of order rho against costs of order 1e-3..1, inside the 1e-6 tolerance of the MIQP backends.
  Smaller is worse, not better: a smaller ridge made DAQP's branch and bound call feasible steps
  infeasible and answer others above the optimum (docs/benchmarks.md, "Design choices,
  measured").  The cost reported is the problem's own, evaluated at DAQP's answer (ridge
  excluded).

The ridge is not always small beside the cost: at full wheel speed it weighs about 1e-5, and a
step whose optimum is far cheaper than that came back too dear.  So the branch and bound picks
the modes, and :func:`polish` then solves the QP of the wheel speeds along those modes, where
the Hessian is definite without any ridge, again on DAQP; its answer replaces the branch and
bound's when it costs less.  The polish is not part of the
timed solve (``solve_time``); ``polish_time`` reports it.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

try:
    import daqp
except ImportError as exc:  # pragma: no cover - exercised only without the extra
    raise ImportError("the DAQP backend needs the optional extra: pip install 'platoon[daqp]'") from exc

from platoon.problem.model import inner_region
from platoon.problem.params import MPCParams
from platoon.problem.tracking import TrackingData, guards_at
from platoon.solvers.mld import build_mld_horizon
from platoon.solvers.result import SequenceResult

__all__ = ["DAQPSolver", "MIQPData", "build_problem"]

#: What stands for "no bound" in DAQP's rows (far beyond any bound of the problem).
_INF = 1e30
_BINARY, _EQUALITY = 16, 5
#: Weight of the exact binary term c * delta (delta - 1), and of the ridge on the rest.
BINARY_WEIGHT = 1e-8
RIDGE = 1e-7


@dataclass(frozen=True)
class MIQPData:
    """One step's MIQP in DAQP's form: ``min 1/2 x'Hx + f'x`` s.t. bounds and ``bl <= Ax <= bu``.

    The first n rows of (bl, bu) bound the variables themselves (DAQP's simple bounds).
    """

    #: Hessian (n, n)
    H: np.ndarray
    #: linear term (n,)
    f: np.ndarray
    #: constraint rows (m, n), after the n simple bounds
    A: np.ndarray
    #: upper bounds (n + m,)
    bu: np.ndarray
    #: lower bounds (n + m,)
    bl: np.ndarray
    #: DAQP's sense per bound row (binary, equality, or 0)
    sense: np.ndarray
    #: columns of q(k+1) per step k
    q_idx: list[np.ndarray]
    #: columns of the mode binaries per step k
    d_idx: list[np.ndarray]
    #: the candidate modes per step k (the binaries' order)
    candidates: list[tuple[int, ...]]


def build_problem(params: MPCParams, data: TrackingData) -> MIQPData:
    """Assemble the horizon's MIQP for DAQP (not timed as its solve)."""
    steps = build_mld_horizon(params, data)
    layout, n = [], 0
    for st in steps:
        nd = len(st.candidates)
        u, q, d, z = (
            np.arange(n, n + 2),
            np.arange(n + 2, n + 7),
            np.arange(n + 7, n + 7 + nd),
            np.arange(n + 7 + nd, n + 7 + 3 * nd),
        )
        layout.append((u, q, d, z))
        n += 7 + 3 * nd
    qw, rw = np.asarray(params.Q, dtype=float), np.asarray(params.R, dtype=float)
    diag = np.full(n, 2.0 * RIDGE)
    f = np.zeros(n)
    lo, hi = np.full(n, -_INF), np.full(n, _INF)
    sense_x = np.zeros(n, dtype=np.int32)
    rows, rlo, rhi, rsense = [], [], [], []
    q0 = data.q0
    for k, (st, (u, q, d, z)) in enumerate(zip(steps, layout)):
        diag[q[:3]] += 2.0 * qw
        f[q[:3]] -= 2.0 * qw * data.ref[k]
        diag[u] += 2.0 * rw
        diag[d] += 2.0 * BINARY_WEIGHT - 2.0 * RIDGE  # binaries: the exact term, no ridge
        f[d] -= BINARY_WEIGHT
        lo[d], hi[d], sense_x[d] = 0.0, 1.0, _BINARY
        lo[q[3:]], hi[q[3:]] = params.omega_min, params.omega_max
        prev = layout[k - 1][1] if k else None
        # q(k+1) - B1 u - B3 z - A q(k) = 0
        block = np.zeros((5, n))
        block[:, q] = np.eye(5)
        block[:, u] -= st.B1
        block[:, z] -= st.B3
        rhs = st.A @ q0 if prev is None else np.zeros(5)
        if prev is not None:
            block[:, prev] -= st.A
        rows.append(block)
        rlo.append(rhs)
        rhi.append(rhs)
        rsense.append(np.full(5, _EQUALITY, dtype=np.int32))
        # E2 delta + E3 z - E1 u - E4 q(k) <= E5
        ineq = np.zeros((len(st.E5), n))
        ineq[:, d] = st.E2
        ineq[:, z] = st.E3
        ineq[:, u] -= st.E1
        upper = st.E5 + (st.E4 @ q0 if prev is None else 0.0)
        if prev is not None:
            ineq[:, prev] -= st.E4
        rows.append(ineq)
        rlo.append(np.full(len(upper), -_INF))
        rhi.append(upper)
        rsense.append(np.zeros(len(upper), dtype=np.int32))
        # Eq. 13: e_k . p(k+1) <= e_k . p_c(k); then the step's other guards (mpc.avoid = "all")
        for e, bound in [(data.e[k], float(data.e[k] @ data.pc[k])), *guards_at(data, k)]:
            safety = np.zeros((1, n))
            safety[0, q[:2]] = e
            rows.append(safety)
            rlo.append(np.array([-_INF]))
            rhi.append(np.array([bound]))
            rsense.append(np.zeros(1, dtype=np.int32))
    return MIQPData(
        np.diag(diag),
        f,
        np.vstack(rows),
        np.concatenate([hi, *rhi]),
        np.concatenate([lo, *rlo]),
        np.concatenate([sense_x, *rsense]),
        [q for _, q, _, _ in layout],
        [d for _, _, d, _ in layout],
        [st.candidates for st in steps],
    )


class DAQPSolver:
    """DAQP MIQP backend with the ``solve(data, previous)`` shape of the others."""

    def __init__(self, params) -> None:
        self.params = params

    def reset(self) -> None:
        """Nothing to forget: every step builds its problem afresh."""

    def solve(
        self, data: TrackingData, previous: tuple[int, ...] | None = None, deadline: float | None = None
    ) -> SequenceResult:
        """Build this step's MIQP and solve it; ``previous`` is not used."""
        t0 = time.perf_counter()
        prob = build_problem(self.params, data)
        build = time.perf_counter() - t0
        # eps_prox 0: the Hessian is made definite above; presolve 0: its MIQP presolve misreports
        # some feasible steps (exit flag -2; found by the hypothesis test).
        x, _, flag, info = daqp.solve(
            prob.H, prob.f, prob.A, prob.bu, prob.bl, prob.sense, eps_prox=0, presolve=0
        )
        res = SequenceResult(False, math.inf, None, None)
        res.extra = {
            "solve_time": float(info["solve_time"]),
            "build_time": build,
            "nodes": int(info["nodes"]),
            "daqp_exitflag": int(flag),
        }
        res.qps = int(info["nodes"])
        if flag != 1:
            return res
        from platoon.problem.predict import predict, trajectory_cost

        omega = np.array([x[q[3:]] for q in prob.q_idx])
        sequence = tuple(cands[int(np.argmax(x[d]))] for cands, d in zip(prob.candidates, prob.d_idx))
        # The cost of DAQP's inputs along its modes, exactly (its z are z = delta P w only to
        # within its tolerance, and the ridge is no part of the problem).
        states, _ = predict(self.params, data.q0, omega, sequence)
        cost = trajectory_cost(self.params, data, omega, states)
        t1 = time.perf_counter()
        polished = polish(self.params, data, sequence)
        res.extra["polish_time"] = time.perf_counter() - t1
        if polished is not None:
            states_p, _ = predict(self.params, data.q0, polished, sequence)
            cost_p = trajectory_cost(self.params, data, polished, states_p)
            if cost_p < cost:
                omega, cost = polished, cost_p
        res.feasible = True
        res.omega = omega
        res.cost = cost
        res.sequence = sequence
        return res


def polish(params: MPCParams, data: TrackingData, sequence: tuple[int, ...]) -> np.ndarray | None:
    """DAQP's QP for the wheel speeds (N, 2) along a fixed mode ``sequence``, without the ridge.

    The ridge that lets the branch and bound run biases the continuous optimum by up to
    rho |x|^2, which is not small beside a cost of 1e-6 at full wheel speed.  With the modes
    fixed, the poses are affine in the wheel speeds w (read off the PWA model, column by
    column), the cost is a definite quadratic in w (Q_x, Q_y > 0 and the heading rows, or R),
    and DAQP solves that QP exactly: the cells (same margin), Eq. 12 and Eq. 13 as rows.
    Returns None when DAQP does not solve it (the branch and bound's answer stands).
    """
    from platoon.problem.predict import predict

    N = params.horizon
    n = 2 * N
    base, _ = predict(params, data.q0, np.zeros((N, 2)), sequence)
    J = np.empty((N, 3, n))  # d pose(k+1) / d w
    for i in range(n):
        unit = np.zeros(n)
        unit[i] = 1.0
        st, _ = predict(params, data.q0, unit.reshape(N, 2), sequence)
        J[:, :, i] = st[1:] - base[1:]
    q, r = np.asarray(params.Q, dtype=float), np.asarray(params.R, dtype=float)
    D = np.eye(n) - np.eye(n, k=-2)  # du = D w - (omega(t-1), 0, ...)
    du0 = np.zeros(n)
    du0[:2] = data.q0[3:5]
    rw = np.tile(r, N)
    H = np.zeros((n, n))
    f = np.zeros(n)
    for k in range(N):
        H += J[k].T @ (q[:, None] * J[k])
        f += J[k].T @ (q * (base[k + 1] - data.ref[k]))
    H += D.T @ (rw[:, None] * D)
    f -= D.T @ (rw * du0)
    rows, lo, hi = [], [], []
    for k in range(1, N):  # theta(k) in the cell of its mode, k >= 1 (theta(0) is measured)
        cell_lo, cell_hi = inner_region(sequence[k], params.modes, params.cell_margin)
        rows.append(J[k - 1, 2])
        lo.append(cell_lo - base[k, 2])
        hi.append(cell_hi - base[k, 2])
    for k in range(N):  # Eq. 13, then the step's other guards (mpc.avoid = "all")
        rows.append(data.e[k] @ J[k, :2])
        lo.append(-_INF)
        hi.append(float(data.e[k] @ (data.pc[k] - base[k + 1, :2])))
        for e, bound in guards_at(data, k):
            rows.append(e @ J[k, :2])
            lo.append(-_INF)
            hi.append(bound - float(e @ base[k + 1, :2]))
    A = np.array(rows).reshape(-1, n)
    bu = np.concatenate([np.full(n, params.omega_max), hi])
    bl = np.concatenate([np.full(n, params.omega_min), lo])
    w, _, flag, _ = daqp.solve(
        2.0 * H, 2.0 * f, A, bu, bl, np.zeros(len(bu), dtype=np.int32), eps_prox=0, presolve=0
    )
    if flag != 1:
        return None
    return np.clip(np.asarray(w, dtype=float), params.omega_min, params.omega_max).reshape(N, 2)
