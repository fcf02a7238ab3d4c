"""The enumeration against brute force and the CPLEX MIQP (the paper's method) on random cases."""

import math

import numpy as np
import pytest

from platoon.control.mpc import HybridMPC
from platoon.problem.model import max_heading_step, mode_region, pwa_input_matrix
from platoon.problem.params import MPCParams
from platoon.problem.tracking import tracking_data
from platoon.studies.cases import random_case

CASES = {1: 300, 2: 300, 3: 200, 4: 200}
BRUTE = {1: 300, 2: 300, 3: 120, 4: 15}  # N = 4: 512 cold QPs a case (and CASES[4] against CPLEX)

#: World-frame headings of the random cases [rad]: beyond one turn, to test the unwrapped modes.
HEADING = 3 * math.pi


def close(a: float, b: float) -> bool:
    return abs(a - b) <= 1e-6 * max(1.0, abs(b))


def check_constraints(p: MPCParams, state, leader, sol, tol=1e-7):
    """Re-simulate the input through the PWA model: Eq. 12, Eq. 13 and the mode regions."""
    data = tracking_data(p, state, leader)
    assert np.all(sol.omega >= p.omega_min - 1e-12) and np.all(sol.omega <= p.omega_max + 1e-12)
    np.testing.assert_allclose(np.cumsum(sol.du, axis=0) + state[3:5], sol.omega, atol=1e-12)
    xi = np.array(state[:3], dtype=float)
    for k in range(p.horizon):
        j = sol.sequence[k]
        lo, hi = mode_region(j, p.modes)
        assert lo - tol <= xi[2] <= hi + tol, f"step {k}: heading outside mode {j}"
        xi = xi + pwa_input_matrix(j, p.modes, p.Ts, p.r, p.l) @ sol.omega[k]
        np.testing.assert_allclose(xi, sol.states[k + 1], atol=1e-12)
        lhs = (xi[:2] - data.pc[k]) @ (leader[k] - data.pc[k])
        assert lhs <= tol * p.d_safe, f"step {k}: Eq. 13 violated by {lhs}"
    # The cost is all of Eq. 8, constants included.
    J = 0.0
    for k in range(p.horizon):
        d = sol.states[k + 1] - data.ref[k]
        J += d @ (np.array(p.Q) * d) + sol.du[k] @ (np.array(p.R) * sol.du[k])
    assert close(sol.cost, J)


@pytest.mark.slow
@pytest.mark.parametrize("N", sorted(CASES))
def test_enumeration_agrees_with_cplex_miqp(N):
    p = MPCParams(horizon=N)
    rng = np.random.default_rng(100 + N)
    enum, cplex = HybridMPC(p), HybridMPC(p, backend="cplex")
    n_infeasible = 0
    for i in range(CASES[N]):
        state, leader = random_case(rng, p, i, heading=HEADING)
        a, b = enum.solve(state, leader), cplex.solve(state, leader)
        assert a.feasible == b.feasible, f"case {i}: enumeration {a.feasible}, CPLEX {b.feasible}"
        if a.feasible:
            assert close(a.cost, b.cost), f"case {i}: J {a.cost} vs CPLEX {b.cost}"
            check_constraints(p, state, leader, a)
            check_constraints(p, state, leader, b, tol=1e-5)
        else:
            n_infeasible += 1
    # The generator must exercise both outcomes.
    assert 0 < n_infeasible < CASES[N] // 2


@pytest.mark.slow
@pytest.mark.parametrize("N", sorted(BRUTE))
def test_enumeration_agrees_with_brute_force(N):
    p = MPCParams(horizon=N)
    rng = np.random.default_rng(200 + N)
    enum, brute = HybridMPC(p), HybridMPC(p, backend="brute")
    pruned = 0
    for i in range(BRUTE[N]):
        state, leader = random_case(rng, p, i, heading=HEADING)
        a, b = enum.solve(state, leader), brute.solve(state, leader)
        assert a.feasible == b.feasible, f"case {i}"
        if a.feasible:
            assert close(a.cost, b.cost), f"case {i}: J {a.cost} vs brute force {b.cost}"
            check_constraints(p, state, leader, b)
        pruned += b.sequences - a.qps
    assert pruned > 0


@pytest.mark.slow
def test_other_parameters_agree_with_cplex():
    """R = 0 (Figs. 6-7), a finer PWA model and faster wheels (a mode jump of 2 per step)."""
    rng = np.random.default_rng(9)
    for p in (
        MPCParams(horizon=2, R=(0.0, 0.0)),
        MPCParams(horizon=3, modes=12),
        MPCParams(horizon=3, omega_min=-4 * math.pi, omega_max=4 * math.pi),
    ):
        enum, cplex = HybridMPC(p), HybridMPC(p, backend="cplex")
        for i in range(60):
            state, leader = random_case(rng, p, i, heading=HEADING)
            a, b = enum.solve(state, leader), cplex.solve(state, leader)
            assert a.feasible == b.feasible
            if a.feasible:
                assert close(a.cost, b.cost)
                check_constraints(p, state, leader, a)
    assert MPCParams(omega_min=-4 * math.pi, omega_max=4 * math.pi).max_mode_jump == 2


def test_warm_started_sequence_of_steps_matches_cold_solves():
    """Workspaces and the shifted previous sequence change the work, never the answer."""
    p = MPCParams(horizon=3)
    warm = HybridMPC(p)
    rng = np.random.default_rng(5)
    for i in range(80):
        state, leader = random_case(rng, p, 2 * i, heading=HEADING)
        a = warm.solve(state, leader)
        b = HybridMPC(p).solve(state, leader)
        assert a.feasible == b.feasible
        if a.feasible:
            assert close(a.cost, b.cost)


def test_infeasible_step_returns_documented_fallback():
    p = MPCParams(horizon=2)
    mpc = HybridMPC(p)
    # Leader 5 cm ahead, follower driving at it at full speed: no input keeps d_safe.
    state = np.array([0.0, 0.0, 0.0, 6.0, 6.0])
    leader = np.array([[0.05, 0.0], [0.05, 0.0]])
    sol = mpc.solve(state, leader)
    assert not sol.feasible and sol.status == "infeasible"
    assert sol.cost == math.inf
    assert np.all(np.isfinite(sol.omega)) and np.all(np.isfinite(sol.du))
    assert np.all(np.abs(sol.omega) <= p.omega_max)
    # Straight back-off as hard as needed, held over the horizon, consistent du and modes.
    assert sol.omega[0, 0] == sol.omega[0, 1] < 0
    np.testing.assert_allclose(sol.omega, np.tile(sol.omega[0], (2, 1)))
    np.testing.assert_allclose(sol.du[0], sol.omega[0] - state[3:5])
    assert sol.modes == (4, 4)
    # Leader 5 cm behind: drive away from it, forwards.
    sol2 = mpc.solve(state, np.array([[-0.05, 0.0], [-0.05, 0.0]]))
    assert not sol2.feasible and sol2.omega[0, 0] == sol2.omega[0, 1] > 0
    # First step safe, the second not (predicted to close in fast): brake to a standstill.
    sol3 = mpc.solve(state, np.array([[0.2, 0.0], [0.01, 0.0]]))
    assert not sol3.feasible
    np.testing.assert_allclose(sol3.omega[0], 0.0)


def test_solution_statistics_are_reported():
    p = MPCParams(horizon=3)
    sol = HybridMPC(p).solve(np.array([0, 0, 0, 3.0, 4.0]), np.array([[0.3, 0.1]] * 3))
    assert sol.feasible and sol.backend == "enumeration"
    assert 1 <= sol.sequences <= p.max_sequences
    assert sol.qps >= 0 and sol.solve_time > 0
    assert all(1 <= m <= p.modes for m in sol.modes)
    assert sol.command.shape == (2,)
    cp = HybridMPC(p, backend="cplex").solve(np.array([0, 0, 0, 3.0, 4.0]), np.array([[0.3, 0.1]] * 3))
    assert cp.stats["build_time"] > 0 and cp.solve_time > 0


@pytest.mark.parametrize(
    "p",
    [
        MPCParams(horizon=4),
        MPCParams(horizon=5, modes=12),
        MPCParams(horizon=3, omega_min=-4 * math.pi, omega_max=4 * math.pi),
    ],
)
def test_reachability_pruning_matches_forward_interval_propagation(p):
    """The precomputed start intervals keep exactly the sequences a forward pass keeps."""
    from platoon.solvers.enumeration import EnumerationSolver, relative_sequences

    solver = EnumerationSolver(p)
    offs = solver.sequences
    assert np.array_equal(offs, relative_sequences(p.horizon, p.max_mode_jump))
    dth = max_heading_step(p.Ts, p.r, p.l, p.omega_min, p.omega_max)
    width = 2 * math.pi / p.modes
    half = width / 2
    kept = 0
    for phi in np.linspace(-half, half, 301):
        lo, hi = np.full(len(offs), phi), np.full(len(offs), phi)
        keep = np.ones(len(offs), dtype=bool)
        inner = half - p.cell_margin  # theta(k), k >= 1, keeps off its cell's edges
        for k in range(1, offs.shape[1]):
            reach = half if k == 1 else inner
            lo = np.maximum(lo, offs[:, k - 1] * width - reach) - dth
            hi = np.minimum(hi, offs[:, k - 1] * width + reach) + dth
            lo = np.maximum(lo, offs[:, k] * width - inner)
            hi = np.minimum(hi, offs[:, k] * width + inner)
            keep &= lo <= hi
        assert np.array_equal(keep, solver.reachable(phi))
        kept += keep.sum()
    assert 0 < kept < len(offs) * 301
