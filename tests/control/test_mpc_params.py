import math

import numpy as np
import pytest

from platoon.control.mpc import HybridMPC
from platoon.problem.params import BACKENDS, MPCParams


def test_defaults_are_table1_with_final_choices():
    p = MPCParams()
    assert (p.r, p.l, p.Ts, p.modes, p.horizon) == (0.0205, 0.053, 0.11, 8, 2)
    assert (p.d_safe, p.eps) == (0.15, 0.006)
    assert p.Q == (1.0, 1.0, 0.1) and p.R == (5e-5, 5e-5)
    assert p.omega_min == -2 * math.pi and p.omega_max == 2 * math.pi
    assert p.max_mode_jump == 1 and p.max_sequences == 3


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"horizon": 0}, "horizon"),
        ({"horizon": 1.5}, "horizon"),
        ({"Ts": 0.0}, "Ts"),
        ({"Ts": -0.1}, "Ts"),
        ({"r": 0}, "r"),
        ({"l": float("nan")}, "l"),
        ({"modes": 2}, "modes"),
        ({"d_safe": 0}, "d_safe"),
        ({"eps": -0.001}, "eps"),
        ({"omega_min": 1.0, "omega_max": 1.0}, "omega_min"),
        ({"omega_min": 2.0, "omega_max": -2.0}, "omega_min"),
        ({"omega_max": float("inf")}, "omega_max"),
        ({"Q": (1.0, -1.0, 0.1)}, "Q"),
        ({"Q": (1.0, 1.0)}, "Q"),
        ({"Q": (0.0, 1.0, 0.1)}, "Q"),
        ({"Q": (1.0, 1.0, 0.0), "R": (0.0, 0.0)}, "Q_theta"),
        ({"R": (-1e-5, 0.0)}, "R"),
        ({"R": 5e-5}, "R"),
        ({"qp_max_iter": 0}, "qp_max_iter"),
        ({"feas_tol": 0}, "feas_tol"),
        ({"horizon": True}, "horizon"),
    ],
)
def test_bad_parameters_name_the_field(kwargs, field):
    with pytest.raises(ValueError, match=rf"^{field}\b"):
        MPCParams(**kwargs)


def test_unknown_keyword_is_rejected():
    with pytest.raises(TypeError):
        MPCParams(horizon_length=2)


def test_params_are_frozen():
    p = MPCParams()
    with pytest.raises(AttributeError):
        p.horizon = 3  # type: ignore[misc]


def test_zero_R_is_allowed():
    assert MPCParams(R=(0.0, 0.0)).R == (0.0, 0.0)


def test_backend_is_checked_and_params_typed():
    with pytest.raises(ValueError, match="backend"):
        HybridMPC(MPCParams(), backend="gurobi")
    with pytest.raises(TypeError, match="MPCParams"):
        HybridMPC({"horizon": 2})  # type: ignore[arg-type]
    assert set(BACKENDS) == {"enumeration", "cplex", "daqp", "brute"}


def test_leader_shape_and_finiteness_are_checked():
    mpc = HybridMPC(MPCParams(horizon=2))
    with pytest.raises(ValueError, match="shape"):
        mpc.solve(np.zeros(5), np.zeros((3, 2)))
    with pytest.raises(ValueError, match="finite"):
        mpc.solve(np.array([0, 0, np.nan, 0, 0]), np.ones((2, 2)))
