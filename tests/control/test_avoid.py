"""Backing away from the predecessor with a robot behind (``mpc.avoid = "all"``, issue 26)."""

import numpy as np
import pytest

from platoon.control.controller import FollowerController
from platoon.problem.params import MPCParams

P = MPCParams(horizon=2, margin=0.014)  # d_safe + margin = 0.164 m


def _moved(back_off, ahead, behind, avoid="all"):
    """Metres moved along the heading in the first step when the predecessor is ``ahead`` m in
    front and another robot ``behind`` m behind (both on the heading's line)."""
    c = FollowerController(P, avoid=avoid, back_off=back_off, own_filter=1.0)
    st = c.step(
        np.array([0.5, 0.5, 0.0]), np.array([0.5 + ahead, 0.5]), now=0.0, others=[(0.5 - behind, 0.5)]
    )
    assert st.omega[0] == pytest.approx(st.omega[1])  # straight back: nothing to turn for
    return P.r * P.Ts * float(st.omega.mean())


@pytest.mark.parametrize("back_off", ["minimal", "safety", "always"])
def test_it_backs_out_of_the_predecessors_way_without_breaking_the_row_behind(back_off):
    """4 mm inside the predecessor's d_safe + margin, 6 mm of room behind: back 4-6 mm."""
    moved = _moved(back_off, ahead=0.160, behind=0.170)
    assert -0.006 - 1e-9 <= moved <= -0.004 + 1e-9


@pytest.mark.parametrize("back_off", ["minimal", "safety", "always"])
def test_boxed_in_it_shares_the_violation_instead_of_backing_into_the_robot_behind(back_off):
    """9 mm inside ahead, 6 mm of room behind: no command meets both; the fallback breaks each
    by 1.5 mm.  Guarding the predecessor only, it backs all 9 mm, 3 mm into the one behind."""
    assert _moved(back_off, ahead=0.155, behind=0.170) == pytest.approx(-0.0075, abs=1e-9)
    alone = _moved("minimal", ahead=0.155, behind=0.170, avoid="predecessor")
    assert alone == pytest.approx(-0.009, abs=1e-6)
