"""More safety rows than the paper's one a step (``mpc.avoid = "all"``): every backend agrees."""

import math

import numpy as np
import pytest

from platoon.control.mpc import HybridMPC, fallback_command
from platoon.problem.params import MPCParams
from platoon.problem.tracking import tracking_data
from platoon.studies.cases import random_case


def _guards(rng, N, count):
    """Half-planes e . (p(k+1) - p(t)) <= rhs near the robot, in random directions and steps."""
    rows = []
    for _ in range(count):
        a = rng.uniform(-math.pi, math.pi)
        rows.append([rng.integers(0, N), math.cos(a), math.sin(a), rng.uniform(-0.002, 0.02)])
    return np.array(rows)


@pytest.mark.slow
@pytest.mark.parametrize("N", [1, 2, 3])
def test_every_backend_solves_the_same_problem_with_more_rows(N):
    """Enumeration = brute force = CPLEX = DAQP on random cases with 1-4 more rows; each row met."""
    p = MPCParams(horizon=N)
    rng = np.random.default_rng(400 + N)
    solvers = {b: HybridMPC(p, backend=b) for b in ("enumeration", "brute", "cplex", "daqp")}
    outcomes = {True: 0, False: 0}
    for i in range(50 if N < 3 else 25):
        state, leader = random_case(rng, p, i, heading=3 * math.pi)
        guards = _guards(rng, N, int(rng.integers(1, 5)))
        sols = {b: s.solve(state, leader, guards=guards) for b, s in solvers.items()}
        a = sols["enumeration"]
        assert a.feasible == sols["brute"].feasible == sols["cplex"].feasible, f"case {i}"
        outcomes[a.feasible] += 1
        if not a.feasible:
            continue
        for b in ("brute", "cplex", "daqp"):
            if sols[b].feasible:  # DAQP may call a feasible case infeasible (its tolerance)
                assert a.cost == pytest.approx(sols[b].cost, rel=1e-6, abs=1e-6), (i, b)
        for k, ex, ey, rhs in guards:
            d = a.states[int(k) + 1, :2] - state[:2]
            assert ex * d[0] + ey * d[1] <= rhs + 1e-7, (i, k)
    assert outcomes[True] >= 10 and outcomes[False] >= 1


def test_no_more_rows_is_the_paper_problem_bit_for_bit():
    p = MPCParams(horizon=2)
    rng = np.random.default_rng(7)
    for i in range(30):
        state, leader = random_case(rng, p, i, heading=3 * math.pi)
        plain, empty = (
            tracking_data(p, state, leader),
            tracking_data(p, state, leader, guards=np.zeros((0, 4))),
        )
        assert all(np.array_equal(x, y) for x, y in zip(plain, empty) if isinstance(x, np.ndarray))


def test_the_fallback_breaks_the_worst_row_least():
    """With rows pulling two ways at the first step, the straight speed of least worst violation."""
    p = MPCParams(horizon=1)
    state, leader = np.array([0.0, 0.0, 0.0, 0.0, 0.0]), np.array([[0.5, 0.0]])
    # Something 5 mm ahead in the way and 1 mm behind: back up, but less than 1 mm a step.
    ahead = [0, 1.0, 0.0, -0.005]
    behind = [0, -1.0, 0.0, -0.001]
    data = tracking_data(p, state, leader, guards=np.array([ahead, behind]))
    s = fallback_command(p, data)
    step = p.r * p.Ts * s[0]  # metres moved along x
    worst = max(step - ahead[3], -step - behind[3])
    # the best straight speed breaks both alike: x = -0.002 m, each row by 3 mm
    assert (
        s[0] == s[1] and step == pytest.approx(-0.002, abs=1e-12) and worst == pytest.approx(0.003, abs=1e-12)
    )


@pytest.mark.slow
def test_the_benchmark_row_with_obstacles_in_reach_has_every_backend_agree():
    """platoon bench's extra row: 4 obstacles in reach of each case; the same answers, honestly costed."""
    from platoon.studies.bench import bench_horizon

    plain = bench_horizon(2, count=40, seed=3, repeats=1)
    row = bench_horizon(2, count=40, seed=3, repeats=1, obstacles=4)
    assert row.obstacles == 4 and row.feasibility_mismatches == 0 and row.dishonest == 0
    assert row.max_cost_diff <= 1e-6
    # the obstacles bind: more QPs a step than on the same cases without them
    assert row.qps_per_step > plain.qps_per_step
