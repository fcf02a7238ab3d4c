"""Every backend's answer costs what it says when the plant runs it (half-open mode cells)."""

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from platoon.control.mpc import HybridMPC
from platoon.problem.oracle import resimulate
from platoon.problem.params import MPCParams

# Found by checking held-out random cases: with closed cells the optimum's theta(2) sits on an
# edge of mode 3's cell, where the plant is still in mode 4: every backend reported 0.0122276 with
# modes (4, 4, 3, 3), and the plant, running (4, 4, 4, 3), paid 0.0125856 for those inputs.
EDGE_STATE = [
    0.816877582243217,
    0.029848897175860145,
    -0.30214507162135495,
    -0.27014277776544926,
    -0.15774568094139685,
]
EDGE_LEADER = [
    [1.0370609965449182, -0.045977669235726853],
    [1.0324983025668708, -0.05311262923359703],
    [1.0279356085888236, -0.06024758923146722],
    [1.0233729146107762, -0.0673825492293374],
]


def tolerance(backend: str, cost: float) -> float:
    return (1e-9 if backend in ("enumeration", "brute") else 1e-6) * max(1.0, abs(cost))


@pytest.mark.parametrize("backend", ["enumeration", "brute", "cplex", "daqp"])
def test_the_edge_case_costs_what_it_says(backend):
    p = MPCParams(horizon=4)
    sol = HybridMPC(p, backend=backend).solve(np.array(EDGE_STATE), np.array(EDGE_LEADER))
    run = resimulate(p, EDGE_STATE, EDGE_LEADER, sol.omega)
    assert sol.feasible and run.sequence == sol.sequence and run.violation <= 1e-9
    assert abs(run.cost - sol.cost) <= tolerance(backend, sol.cost)
    assert sol.cost == pytest.approx(0.0122276, abs=1e-7)
    if backend in ("cplex", "daqp"):
        assert sol.solve_time > 0 and sol.stats["build_time"] > 0  # the solve call alone, apart


def test_without_the_margin_the_edge_case_is_mispriced():
    """The oracle catches the flaw the margin fixes (so the test above can fail)."""
    p = MPCParams(horizon=4, cell_margin=0.0)
    sol = HybridMPC(p).solve(np.array(EDGE_STATE), np.array(EDGE_LEADER))
    run = resimulate(p, EDGE_STATE, EDGE_LEADER, sol.omega)
    assert run.sequence != sol.sequence and run.cost - sol.cost > 3e-4


finite = st.floats(allow_nan=False, allow_infinity=False)


@st.composite
def steps(draw):
    horizon = draw(st.integers(1, 4))
    p = MPCParams(horizon=horizon, R=draw(st.sampled_from([(0.0, 0.0), (5e-5, 5e-5)])))
    x, y = draw(finite.filter(lambda v: abs(v) <= 1)), draw(finite.filter(lambda v: abs(v) <= 1))
    th = draw(st.floats(-3 * math.pi, 3 * math.pi))
    w = [draw(st.floats(p.omega_min, p.omega_max)) for _ in range(2)]
    ang, dist = draw(st.floats(-math.pi, math.pi)), draw(st.floats(0.02, 0.4))
    vx, vy = draw(st.floats(-0.12, 0.12)), draw(st.floats(-0.12, 0.12))
    lead = [
        [x + dist * math.cos(ang) + vx * p.Ts * k, y + dist * math.sin(ang) + vy * p.Ts * k]
        for k in range(1, horizon + 1)
    ]
    return p, [x, y, th, *w], lead


SOLVERS: dict = {}


def solver(p: MPCParams, backend: str) -> HybridMPC:
    key = (p, backend)
    if key not in SOLVERS:
        SOLVERS[key] = HybridMPC(p, backend=backend)
    SOLVERS[key].reset()
    return SOLVERS[key]


#: Cases hypothesis found where a peer decides otherwise at its tolerance (see the test).
PEER_CASES = [
    (  # DAQP: infeasible; brute force, CPLEX, the enumeration: feasible
        MPCParams(horizon=3, R=(0.0, 0.0)),
        [0.0, 0.0, 5.5, 0.0, 0.0],
        [
            [-0.00804191848056086, -0.14392262086138125],
            [-0.00804191848056086, -0.13962574586138124],
            [-0.00804191848056086, -0.13532887086138126],
        ],
    ),
    (  # CPLEX: 1.3e-5 below the exact optimum, a safety row bent by 5.6e-7
        MPCParams(horizon=3, R=(0.0, 0.0)),
        [0.0, 0.0, 2.5, 0.0, 0.0],
        [
            [-0.00804191848056086, -0.14306324586138125],
            [-0.00804191848056086, -0.13790699586138125],
            [-0.00804191848056086, -0.13275074586138125],
        ],
    ),
    (  # CPLEX: says 1.0e-8 below what its inputs cost (the enumeration's, resimulated)
        MPCParams(horizon=4, R=(0.0, 0.0), eps=0.006, margin=0.0, headway=0.0, Q=(1.0, 1.0, 0.1)),
        [0.0, 0.0, -0.5, 0.0, 0.0],
        [[0.20718333769141373, -0.08155286780431528]] * 4,
    ),
]


@pytest.mark.slow
@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(steps())
@example(PEER_CASES[0])
@example(PEER_CASES[1])
@example(PEER_CASES[2])
# The leader straight behind (theta = 3 pi, the leader at heading 0): the reference heading pi
# either way; the backends and the oracle take the same one (docs/design.md: -pi).
@example((MPCParams(horizon=1, R=(0.0, 0.0)), [0.0, 0.0, 3 * math.pi, 0.0, 0.0], [[0.25, 0.0]]))
def test_every_backend_answer_resimulates_to_its_cost_and_none_is_beaten(case):
    p, state, lead = case
    backends = ["enumeration", "cplex", "daqp"] + (["brute"] if p.horizon <= 3 else [])
    sols = {b: solver(p, b).solve(np.array(state), np.array(lead)) for b in backends}
    feasible = {b: s.feasible for b, s in sols.items()}
    # The exact verdict is brute force's where it runs; the MIQP peers decide at their 1e-6
    # tolerance, so on the boundary one of them may say otherwise (DAQP was seen to call a case
    # infeasible that brute force, CPLEX and the enumeration solve): the enumeration agrees with
    # brute force, and with at least one other backend.
    if "brute" in sols:
        assert feasible["enumeration"] == feasible["brute"], feasible
    assert sum(v == feasible["enumeration"] for v in feasible.values()) >= 2, feasible
    if not feasible["enumeration"]:
        return
    runs = {b: resimulate(p, state, lead, s.omega) for b, s in sols.items() if s.feasible}
    for b, run in runs.items():
        sol = sols[b]
        assert run.sequence == sol.sequence, b
        assert run.violation <= (1e-9 if b in ("enumeration", "brute") else 1e-6), (b, run.violation)
        assert abs(run.cost - sol.cost) <= tolerance(b, sol.cost), (b, run.cost, sol.cost)
    # Nobody costs more than the exact optimum beyond its own tolerance, and no answer that
    # meets every constraint exactly (1e-9) beats the exact ones.  An MIQP answer that bends a
    # constraint within its 1e-6 may cost less (CPLEX was seen 1.3e-5 below, a safety row bent
    # by 5.6e-7): that is its tolerance, not a better answer.  An answer's cost there is what
    # its inputs cost the plant (CPLEX was seen to say 1.0e-8 less than its inputs cost, within
    # its 1e-6: the same inputs as the enumeration's to 3e-6, the same cost resimulated).
    best_exact = min(sols[b].cost for b in ("enumeration", "brute") if b in runs)
    exactly_feasible = min(run.cost for run in runs.values() if run.violation <= 1e-9)
    for b in runs:
        assert sols[b].cost <= best_exact + tolerance(b, best_exact), (b, sols[b].cost, best_exact)
    for b in ("enumeration", "brute"):
        if b in runs:
            assert sols[b].cost <= exactly_feasible + tolerance(b, exactly_feasible), (b, sols[b].cost)


def test_a_time_budget_returns_the_best_so_far_and_says_so():
    """A budget too short for the search: the answer is feasible, marked, and no better than the optimum."""
    p = MPCParams(horizon=5)
    from platoon.studies.cases import random_cases

    full, rushed = HybridMPC(p), HybridMPC(p, time_budget=1e-9)
    limited = 0
    for state, lead in random_cases(p, 60, 3):
        a, b = full.solve(state, lead), rushed.solve(state, lead)
        assert a.optimal and a.status in ("optimal", "infeasible")
        if b.status == "time_limit":
            limited += 1
            assert not b.optimal
            if b.feasible:
                run = resimulate(p, state, lead, b.omega)
                assert run.violation <= 1e-9 and abs(run.cost - b.cost) <= 1e-9 * max(1, b.cost)
                assert b.cost >= a.cost - 1e-9 * max(1, a.cost)
        else:
            assert b.status == a.status and (not a.feasible or b.cost == pytest.approx(a.cost, rel=1e-12))
    assert limited > 0  # the budget bit: some steps needed QPs after the batched bounds
    with pytest.raises(ValueError, match="time_budget"):
        HybridMPC(p, time_budget=-1.0)


def test_a_sequence_qp_out_of_time_says_so_and_gives_no_verdict():
    """With no time left, a QP that needs its phase 1 is given up (timed_out), not called infeasible."""
    import time

    from platoon.problem.tracking import tracking_data
    from platoon.solvers.enumeration import EnumerationSolver
    from platoon.solvers.kernels import OPEN
    from platoon.studies.cases import random_cases

    p = MPCParams(horizon=6)
    solver = EnumerationSolver(p)
    given_up = settled = 0
    for state, lead in random_cases(p, 40, 21):
        st = solver._prepare(tracking_data(p, state, lead))
        for s in np.flatnonzero(st.status == OPEN)[:6]:
            C, lo, hi = solver._rows(int(s), st)
            args = (st.offs[s], st.G[s], st.b[s], st.cc, C, lo, hi)
            solver.reset()
            x, _, _ = solver._qps.solve(*args)
            slow = solver._qps._shared is None  # the quick solve did not converge
            assert not solver._qps.timed_out
            solver.reset()
            x_late, _, _ = solver._qps.solve(*args, deadline=time.perf_counter())
            if slow:
                assert solver._qps.timed_out and x_late is None
                given_up += 1
            else:
                assert not solver._qps.timed_out and x_late is not None
                np.testing.assert_allclose(x_late, x, atol=1e-9)
                settled += 1
    assert given_up > 0 and settled > 0


def test_the_oracle_and_the_kernels_price_the_same_plant_two_ways():
    """resimulate (plain Python) against predict + trajectory_cost (compiled roll and reference):
    independent implementations of Eqs. 5 and 8 that must agree to rounding."""
    from platoon.problem.predict import predict, trajectory_cost
    from platoon.problem.tracking import tracking_data
    from platoon.studies.cases import random_cases

    rng = np.random.default_rng(11)
    for horizon in (1, 3, 5):
        p = MPCParams(horizon=horizon, headway=0.3, margin=0.01)
        for state, lead in random_cases(p, 40, horizon):
            omega = rng.uniform(p.omega_min, p.omega_max, (horizon, 2))
            data = tracking_data(p, state, lead)
            states, seq = predict(p, data.q0, omega)
            run = resimulate(p, state, lead, omega)
            assert run.sequence == seq
            assert run.cost == pytest.approx(trajectory_cost(p, data, omega, states), rel=1e-12, abs=1e-15)
            safety = float(np.max(np.einsum("kd,kd->k", data.e, states[1:, :2] - data.pc)))
            assert run.violation == pytest.approx(max(safety, 0.0), abs=1e-12)
