"""A predecessor's plan as the follower's prediction (issue 27, the controller's part)."""

import numpy as np
import pytest

from platoon.control.controller import FollowerController
from platoon.problem.params import MPCParams
from platoon.problem.radio import align_plan
from platoon.problem.tracking import plan_reference, tracking_data

P = MPCParams(horizon=3, margin=0.014)


def test_a_plan_is_read_from_where_now_falls_in_it_and_held_at_its_end():
    plan = np.array([[0.1 * j, 0.0] for j in range(1, 6)])  # made at 1.0 s: for 1.11 .. 1.55 s
    # used two periods later: its 3rd, 4th, 5th positions, then held
    assert align_plan(plan, 1.0, 1.22, 0.11, 3) == pytest.approx(plan[[2, 3, 4]])
    assert align_plan(plan, 1.0, 1.44, 0.11, 3) == pytest.approx(plan[[4, 4, 4]])
    with pytest.raises(ValueError, match="not a period later"):
        align_plan(plan, 1.0, 1.0, 0.11, 3)


def test_the_plan_moves_the_reference_and_not_eq13():
    """Reference behind the plan's positions; the safety rows those of the observed position."""
    state, held = np.zeros(5), np.array([[0.2, 0.0]] * 3)
    plan = np.array([[0.21, 0.0], [0.22, 0.0], [0.23, 0.0]])
    refs = plan_reference(P, state, plan)
    assert refs[:, 0] == pytest.approx(plan[:, 0] - P.desired_distance(state[3:5]))
    aimed, plain = tracking_data(P, state, held, refs), tracking_data(P, state, held)
    assert np.array_equal(aimed.rows_e, plain.rows_e) and np.array_equal(aimed.rows_rhs, plain.rows_rhs)
    assert np.array_equal(aimed.ref, refs) and not np.array_equal(aimed.ref, plain.ref)


def test_a_wrong_plan_cannot_take_the_follower_inside_d_safe_of_where_its_predecessor_stands():
    """The predecessor planned to drive on but stands 0.17 m ahead: every predicted step keeps Eq. 13."""
    c = FollowerController(P, back_off="always", own_filter=1.0)
    own, lead = np.array([0.0, 0.0, 0.0]), np.array([0.17, 0.0])
    plan = np.array([[0.17 + 0.05 * (k + 1), 0.0] for k in range(3)])  # a lie: it does not move
    st = c.step(own, lead, now=0.0, lead_plan=plan)
    assert st.solution.feasible
    for p in st.solution.states[1:]:
        assert p[0] <= 0.17 - P.safe_distance + 1e-9  # never past d_safe + margin short of it
    plain = FollowerController(P, back_off="always", own_filter=1.0).step(own, lead, now=0.0)
    # and the plan still counts: it drives on faster than without it, up to Eq. 13
    assert st.omega.mean() > plain.omega.mean()
