"""The enumeration's pruning is sound: Lagrangian bounds never exceed a sequence's optimum, and
Farkas-style certificates only ever mark sequences that really are infeasible.

The oracle is DAQP solving every sequence's QP on its own (a different solver from ProxSuite,
which the enumeration uses), on seeded random steps of the benchmark's kind.
"""

from __future__ import annotations

import numpy as np
import pytest

from platoon.problem.params import MPCParams
from platoon.problem.tracking import tracking_data
from platoon.solvers.enumeration import EnumerationSolver
from platoon.solvers.kernels import UNREACHABLE
from platoon.studies.cases import random_cases


def reachable(st) -> np.ndarray:
    return np.flatnonzero(st.status != UNREACHABLE)


def sequence_qps(solver: EnumerationSolver, data, sequence_optimum):
    """(step data, rows C, lo, hi, and per sequence: DAQP's optimum or inf if infeasible)."""
    st = solver._prepare(data)
    rows = [solver._rows(s, st) for s in range(len(st.offs))]
    C, lo, hi = (np.array([r[i] for r in rows]) for i in range(3))
    opt = np.full(len(st.offs), np.inf)
    for s in reachable(st):
        flag, opt[s] = sequence_optimum(solver, st, s)
        assert flag in (1, -1), f"DAQP exit flag {flag}"
    return st, C, lo, hi, opt


@pytest.mark.parametrize("horizon", [3, 4])
def test_lagrangian_bounds_never_exceed_a_sequence_optimum(horizon, rng, sequence_optimum):
    p = MPCParams(horizon=horizon)
    solver = EnumerationSolver(p)
    m = 2 * horizon - 1
    checked = tight = 0
    for state, leader in random_cases(p, 12, 77 + horizon):
        data = tracking_data(p, state, leader)
        st, C, lo, hi, opt = sequence_qps(solver, data, sequence_optimum)
        idx = reachable(st)
        feasible = np.isfinite(opt[idx])
        if not feasible.any():
            continue
        # Multipliers of a real answer (the best sequence's, from ProxSuite) and random ones.
        best = int(np.argmin(opt))
        solver._qps.solve(st.offs[best], st.G[best], st.b[best], st.cc, C[best], lo[best], hi[best])
        trials = [solver._qps.last_duals]
        for _ in range(4):
            nu = rng.normal(size=m) * 10.0 ** rng.uniform(-3, 1)
            nu[horizon - 1 :] = np.abs(nu[horizon - 1 :])
            trials.append(nu)
        for nu in trials:
            bound = solver._dual_bounds(nu, idx, st)
            gap = opt[idx][feasible] - bound[feasible]
            assert np.all(gap >= -1e-6 * np.maximum(1.0, np.abs(opt[idx][feasible]))), gap.min()
            checked += int(feasible.sum())
        # At the best sequence, its own multipliers and answer make the bound (nearly) exact.
        b0 = solver._dual_bounds(trials[0], np.array([best]), st)[0]
        tight += abs(b0 - opt[best]) <= 1e-6 * max(1.0, abs(opt[best]))
    assert checked > 100
    assert tight >= 3  # the bound is worth something, not just valid


@pytest.mark.parametrize("horizon", [3, 4])
def test_farkas_certificates_only_mark_infeasible_sequences(horizon, rng, sequence_optimum):
    p = MPCParams(horizon=horizon)
    solver = EnumerationSolver(p)
    m = 2 * horizon - 1
    certified = 0
    for state, leader in random_cases(p, 40, 91 + horizon):
        data = tracking_data(p, state, leader)
        st, C, lo, hi, opt = sequence_qps(solver, data, sequence_optimum)
        idx = reachable(st)
        infeasible = ~np.isfinite(opt[idx])
        weights = [rng.normal(size=m) for _ in range(3)]
        for s in idx[infeasible][:12]:
            ok, y = solver._qps._phase1(C[s], lo[s], hi[s])
            assert not ok  # ProxSuite's phase 1 agrees with DAQP
            weights.append(y)
        for y in weights:
            dead = solver._farkas_certified(y, idx, st)
            assert not np.any(dead & ~infeasible), "a feasible sequence was certified infeasible"
            certified += int(dead.sum())
    assert certified > 0
