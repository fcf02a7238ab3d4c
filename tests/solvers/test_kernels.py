"""The compiled kernels against independent oracles.

``box_min`` against DAQP's QP on random definite box QPs (including the family's own Hessians),
``screen`` against a plain numpy re-computation of its data and against DAQP per sequence: every
sequence it calls EXACT has its box minimiser as the QP's optimum, every CERTIFIED one is
infeasible, every PRUNED or open one has a bound no higher than its optimum, and the open ones
come in the promised order.
"""

from __future__ import annotations

import daqp  # a test extra: the oracle must be there
import numpy as np
import pytest

from platoon.problem.model import mode_angle
from platoon.problem.params import MPCParams
from platoon.problem.tracking import tracking_data
from platoon.solvers.enumeration import EnumerationSolver
from platoon.solvers.kernels import CERTIFIED, EXACT, OPEN, PRUNED, UNREACHABLE, box_min
from platoon.studies.cases import random_cases


def daqp_qp(H, f, A, bu, bl):
    """DAQP's minimiser and exit flag of 1/2 x'Hx + f'x s.t. bl <= (x, Ax) <= bu."""
    x, _, flag, _ = daqp.solve(H, f, A, bu, bl, np.zeros(len(bu), dtype=np.int32))
    return np.asarray(x), flag


def random_definite(rng, n):
    A = rng.normal(size=(n + 3, n)) * 10.0 ** rng.uniform(-3, 0, n)
    return A.T @ A + 1e-8 * np.eye(n)


@pytest.mark.parametrize("n", [1, 2, 4, 8, 12, 16])
def test_box_min_matches_daqp(n, rng):
    for _ in range(60):
        G = random_definite(rng, n)
        x_free = rng.uniform(-3, 3, n)  # the unconstrained minimiser, often outside the box
        b = G @ x_free
        lo, hi = -1.0, 1.0
        x = np.empty(n)
        kkt, bound = box_min(G, b, lo, hi, x)
        ref, flag = daqp_qp(2 * G, -2 * b, np.zeros((0, n)), np.full(n, hi), np.full(n, lo))
        assert flag == 1
        f_ref = ref @ G @ ref - 2 * b @ ref
        f_x = x @ G @ x - 2 * b @ x
        scale = max(1.0, abs(f_ref))
        assert kkt
        assert np.all((x >= lo) & (x <= hi))
        assert abs(f_x - f_ref) <= 1e-9 * scale, (f_x, f_ref)
        # The bound is a lower bound, and exact at the minimiser.
        assert bound <= f_ref + 1e-9 * scale
        assert abs(bound - f_ref) <= 1e-8 * scale


def test_box_min_inside_the_box_is_the_free_minimiser(rng):
    G = random_definite(rng, 6)
    target = rng.uniform(-0.5, 0.5, 6)
    x = np.empty(6)
    kkt, bound = box_min(G, G @ target, -1.0, 1.0, x)
    assert kkt
    np.testing.assert_allclose(x, target, atol=1e-9)
    assert bound == pytest.approx(-target @ G @ target, rel=1e-9)


@pytest.mark.parametrize("horizon", [2, 3, 5])
def test_screen_keeps_its_promises(horizon, sequence_optimum):
    p = MPCParams(horizon=horizon)
    solver = EnumerationSolver(p)
    seen = dict.fromkeys((EXACT, OPEN, CERTIFIED, PRUNED), 0)
    for state, leader in random_cases(p, 30, 5 + horizon):
        data = tracking_data(p, state, leader)
        st = solver._prepare(data)
        fam = st.family
        phi = float(data.q0[2]) - float(mode_angle(data.j0, p.modes))
        np.testing.assert_array_equal(st.status != UNREACHABLE, solver.reachable(phi))
        for s in np.flatnonzero(st.status != UNREACHABLE):
            seen[int(st.status[s])] = seen.get(int(st.status[s]), 0) + 1
            # The data, recomputed with numpy.
            np.testing.assert_allclose(st.b[s], fam.Mt[s] @ data.c, rtol=1e-12, atol=1e-15)
            raw = fam.dirs[s] @ data.e[:, :, None]
            norms = np.sqrt(2.0 * (raw[..., 0] ** 2).sum(axis=1))
            np.testing.assert_allclose(st.P[s], raw[..., 0] / norms[:, None], rtol=1e-12, atol=1e-15)
            np.testing.assert_allclose(st.rhs_n[s], data.safety_rhs / norms, rtol=1e-12)
            # Each sequence's QP on DAQP.
            flag, opt = sequence_optimum(solver, st, s)
            assert flag in (1, -1)
            tol = 1e-7 * max(1.0, abs(opt)) if flag == 1 else 0.0
            if st.status[s] == CERTIFIED:
                assert flag == -1, "certified infeasible, but DAQP solved it"
            elif st.status[s] == EXACT:
                assert flag == 1 and abs(st.lb[s] - opt) <= tol, (st.lb[s], opt)
            else:
                assert st.lb[s] <= opt + tol
        best = st.best
        if best >= 0:
            exact = np.flatnonzero(st.status == EXACT)
            assert st.lb[best] == st.lb[exact].min()
            assert np.all(st.lb[st.status == PRUNED] >= st.lb[best] - 1e-12 * max(1, abs(st.lb[best])))
        np.testing.assert_array_equal(np.sort(st.order), np.flatnonzero(st.status == OPEN))
        assert np.all(np.diff(st.lb[st.order]) >= 0)
    assert min(seen.values()) > 0, seen  # every verdict was exercised


def test_the_previous_sequence_goes_first_among_the_open_ones():
    p = MPCParams(horizon=4)
    solver = EnumerationSolver(p)
    moved = 0
    for state, leader in random_cases(p, 60, 3):
        data = tracking_data(p, state, leader)
        st = solver._prepare(data)
        if len(st.order) < 2:
            continue
        first = st.order.copy()  # the work arrays are the next step's too
        last = int(first[-1])
        offs = st.offs[last]
        # A previous sequence whose shift is this one: (j0 + offs[0], j0 + offs[0..N-2]) then held.
        if offs[-1] != offs[-2]:
            continue
        previous = tuple(int(data.j0 + v) for v in np.concatenate([[offs[0]], offs[:-1]]))
        st2 = solver._prepare(data, previous)
        assert int(st2.order[0]) == last
        assert sorted(st2.order.tolist()) == sorted(first.tolist())
        moved += 1
    assert moved > 0


@pytest.mark.parametrize("n", [2, 4])
def test_box_min_agrees_with_the_numpy_box_qp_oracle(n, rng):
    # The batched numpy box QP the solver used before box_min, kept as an oracle of it.
    from boxqp_oracle import box_patterns, box_qp, box_qp_patterns

    G = np.stack([random_definite(rng, n) for _ in range(40)])
    b = np.einsum("sij,sj->si", G, rng.uniform(-3, 3, (40, n)))
    x_np, bound_np, ok = box_qp(G, b, 0.0, -1.0, 1.0, max_iter=4 * n)
    x_pt, bound_pt, ok_pt = box_qp_patterns(box_patterns(G, -1.0, 1.0), G, b, 0.0, -1.0, 1.0)
    assert ok.all() and ok_pt.all()
    for s in range(40):
        x = np.empty(n)
        kkt, bound = box_min(G[s], b[s], -1.0, 1.0, x)
        assert kkt
        np.testing.assert_allclose(x_np[s], x, atol=1e-8)
        np.testing.assert_allclose(x_pt[s], x, atol=1e-8)
        assert bound_np[s] == pytest.approx(bound, rel=1e-8, abs=1e-12)
        assert bound_pt[s] == pytest.approx(bound, rel=1e-8, abs=1e-12)


def test_an_answer_outlives_the_next_solve():
    # The solver's work arrays are overwritten every step; what it returns must not be them.
    from platoon.control.mpc import HybridMPC

    p = MPCParams(horizon=3)
    mpc = HybridMPC(p)
    cases = random_cases(p, 40, 11)
    kept = []
    for state, leader in cases:
        sol = mpc.solve(state, leader)
        kept.append((sol, sol.omega.copy(), sol.states.copy(), sol.du.copy()))
    hits = 0
    for sol, omega, states, du in kept:
        np.testing.assert_array_equal(sol.omega, omega)
        np.testing.assert_array_equal(sol.states, states)
        np.testing.assert_array_equal(sol.du, du)
        hits += sol.feasible and sol.stats["unconstrained_hits"] > 0
    assert hits > 5  # answers taken straight from the work arrays were among them


def test_the_box_certificate_holds_at_the_edge_of_reach(sequence_optimum):
    """Leader dead ahead, just inside and just beyond what full reverse reaches in one step.

    Full reverse moves the robot r Ts omega_max back in one period: a predecessor closer than
    d_safe by less than that leaves step 0 feasible (no certificate may fire), by more, nothing
    is feasible (the certificate settles every sequence).  The sweep runs down to a few
    micrometres either side of the edge, so a certificate loosened by any tolerance shows.
    """
    p = MPCParams(horizon=3)
    solver = EnumerationSolver(p)
    reach = p.r * p.Ts * p.omega_max  # [m] in one step at full reverse
    verdicts = set()
    for offset in (-3e-4, -3e-5, -3e-6, 3e-6, 3e-5, 3e-4):
        d = p.safe_distance - reach + offset  # > d_safe - reach: within reach
        state = np.zeros(5)
        leader = np.tile([d, 0.0], (p.horizon, 1))
        data = tracking_data(p, state, leader)
        st = solver._prepare(data)
        for s in np.flatnonzero(st.status != UNREACHABLE):
            flag, _ = sequence_optimum(solver, st, s)
            if st.status[s] == CERTIFIED:
                assert flag == -1, (offset, s)
            verdicts.add((offset > 0, int(st.status[s]) == CERTIFIED, flag == 1))
    # Within reach some sequence is feasible and none of those certified; beyond it, certified.
    assert (True, False, True) in verdicts and (False, True, False) in verdicts
    assert (True, True, True) not in verdicts
