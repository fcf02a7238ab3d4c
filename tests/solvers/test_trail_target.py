"""A reference of its own (``platoon.reference = "trail"``): every backend solves the same problem."""

import math

import numpy as np
import pytest

from platoon.control.mpc import HybridMPC
from platoon.problem.params import MPCParams
from platoon.problem.tracking import tracking_data
from platoon.problem.trail import Trail
from platoon.studies.cases import random_case


def _target(rng, state, leader):
    """A point near d_des behind the leader, off its straight line, at some heading."""
    lx, ly = leader[0]
    a = rng.uniform(-math.pi, math.pi)
    return np.array([lx + 0.17 * math.cos(a), ly + 0.17 * math.sin(a), rng.uniform(-4, 4)])


@pytest.mark.slow
@pytest.mark.parametrize("N", [1, 2, 3])
def test_a_target_of_its_own_is_solved_alike_by_enumeration_brute_force_and_cplex(N):
    """Costs equal brute force's and CPLEX's; Eq. 8's cost with the target is what is minimised."""
    p = MPCParams(horizon=N)
    rng = np.random.default_rng(300 + N)
    enum, brute, cplex = HybridMPC(p), HybridMPC(p, backend="brute"), HybridMPC(p, backend="cplex")
    solved = 0
    for i in range(60 if N < 3 else 25):
        state, leader = random_case(rng, p, i, heading=3 * math.pi)
        target = _target(rng, state, leader)
        a, b, c = (
            enum.solve(state, leader, target),
            brute.solve(state, leader, target),
            cplex.solve(state, leader, target),
        )
        assert a.feasible == b.feasible == c.feasible, f"case {i}"
        if not a.feasible:
            continue
        solved += 1
        assert a.cost == pytest.approx(b.cost, rel=1e-6, abs=1e-9) and a.cost == pytest.approx(
            c.cost, rel=1e-6, abs=1e-6
        )
        # Eq. 8 by hand, the target the reference of every step (its heading unwrapped near theta).
        th = state[2] + (target[2] - state[2] + math.pi) % (2 * math.pi) - math.pi
        ref = np.array([target[0], target[1], th])
        J = sum(
            (a.states[k + 1] - ref) @ (np.array(p.Q) * (a.states[k + 1] - ref))
            + a.du[k] @ (np.array(p.R) * a.du[k])
            for k in range(N)
        )
        assert a.cost == pytest.approx(J, rel=1e-9, abs=1e-12)
        # Eq. 13 is the leader's, whatever the target.
        plain = tracking_data(p, state, leader)
        aimed = tracking_data(p, state, leader, target)
        assert np.array_equal(plain.pc, aimed.pc) and np.array_equal(plain.safety_rhs, aimed.safety_rhs)
    assert solved >= 10


def test_the_trail_point_is_the_arc_behind_with_the_paths_heading():
    """On a circle of radius 1 driven anticlockwise: d of arc back is d radians back."""
    trail = Trail(keep=0.5)
    assert trail.behind(0.17, (1.0, 0.0)) is None  # nothing seen yet
    for k in range(300):
        trail.push(math.cos(k * 0.005), math.sin(k * 0.005))
    head = (math.cos(1.5), math.sin(1.5))
    at = trail.behind(0.17, head)
    # chords of 5 mrad on a unit circle: the arc is within 1e-5 of the polyline's
    assert at[:2] == pytest.approx([math.cos(1.33), math.sin(1.33)], abs=1e-4)
    assert at[2] == pytest.approx(1.33 + math.pi / 2, abs=2e-3)
    # kept: about ``keep`` of arc, points at least 4 mm apart
    arc = sum(math.dist(a, b) for a, b in zip(trail.points, trail.points[1:]))
    assert 0.5 <= arc <= 0.5 + 0.01
    assert trail.behind(0.6, head) is None  # longer than the trail: the direct reference
