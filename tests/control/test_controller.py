"""The follower controller's own additions to the paper's loop: observer, frame mean, back-off."""

import math

import numpy as np
import pytest

from platoon.config import load_config
from platoon.control.controller import FollowerController, from_config
from platoon.control.observation import smooth_frames
from platoon.problem.params import MPCParams


def test_unknown_and_out_of_range_arguments_are_refused():
    with pytest.raises(ValueError, match="own_filter"):
        FollowerController(own_filter=0.0)
    with pytest.raises(ValueError, match="own_filter"):
        FollowerController(own_filter=1.5)
    with pytest.raises(ValueError, match="back_off"):
        FollowerController(back_off="never")
    for mode in ("minimal", "safety", "always"):
        assert FollowerController(back_off=mode).back_off == mode
    with pytest.raises(TypeError):
        FollowerController(filter=0.3)


def test_from_config_passes_every_controller_setting():
    cfg = load_config(
        overrides=[
            "mpc.own_filter=0.5",
            'mpc.back_off="always"',
            'mpc.prediction="constant_velocity"',
            "mpc.delay_compensation=false",
            "mpc.horizon=1",
        ]
    )
    ctrl = from_config(cfg)
    assert (ctrl.own_filter, ctrl.back_off, ctrl.prediction, ctrl.delay_compensation) == (
        0.5,
        "always",
        "constant_velocity",
        False,
    )
    assert ctrl.params.horizon == 1
    default = from_config(load_config())
    assert (default.own_filter, default.back_off) == (0.3, "minimal")


def test_smooth_frames_averages_the_frames_within_the_window():
    frames = [{"t": k / 30, "x": float(k), "y": 2.0 * k} for k in range(6)]
    xy, used = smooth_frames(frames, 0.1)
    assert used == pytest.approx([3 / 30, 4 / 30, 5 / 30])
    np.testing.assert_allclose(xy, [4.0, 8.0])
    xy, used = smooth_frames(frames, 0.0)  # the newest frame alone
    assert used == [5 / 30] and list(xy) == [5.0, 10.0]
    with pytest.raises(ValueError):
        smooth_frames([], 0.1)


def test_observer_shrinks_the_error_of_noisy_frames_of_a_standing_robot():
    rng = np.random.default_rng(1)
    truth = np.array([0.3, 0.2, 0.1])
    errors = {}
    for gain in (1.0, 0.3):
        ctrl = FollowerController(MPCParams(), own_filter=gain)
        errs = []
        for k in range(200):
            ctrl.omega_prev = np.zeros(2)  # standing: dead reckoning keeps the estimate
            frame = truth + rng.normal(0, [0.001, 0.001, 0.01])
            est = ctrl.estimate(frame, own_t=k * 0.11, now=k * 0.11)
            errs.append(math.dist(est[:2], truth[:2]))
        errors[gain] = np.sqrt(np.mean(np.square(errs[20:])))
    # A first-order blend with gain a keeps sqrt(a / (2 - a)) of the noise: 0.42 at a = 0.3.
    assert errors[0.3] < 0.55 * errors[1.0]


def test_observer_follows_a_moving_robot_by_its_commands():
    p = MPCParams()
    ctrl = FollowerController(p, own_filter=0.3)
    w = np.array([4.0, 4.0])
    x = 0.0
    for k in range(20):
        now = k * p.Ts
        est = ctrl.estimate(np.array([x, 0.0, 0.0]), own_t=now, now=now)
        assert est[0] == pytest.approx(x, abs=1e-12)  # exact frames of exact motion: no lag
        ctrl.record_command(now, w)
        x += p.r * 4.0 * p.Ts


def lead_ahead(gap):
    """A follower at the origin facing +x, its (standing) predecessor ``gap`` ahead."""
    return np.array([0.0, 0.0, 0.0]), np.array([gap, 0.0])


@pytest.mark.parametrize("gap, reverses_with_safety", [(0.152, False), (0.146, True)])
def test_back_off_only_for_safety(gap, reverses_with_safety):
    own, lead = lead_ahead(gap)
    # Inside d_safe + eps, the optimum backs up to win the margin back.
    free = FollowerController(MPCParams(), back_off="always").step(own, lead)
    assert free.omega.sum() < 0 and not free.held_back
    safe = FollowerController(MPCParams(), back_off="safety").step(own, lead)
    if reverses_with_safety:  # inside d_safe: Eq. 13 makes it back up, and it does
        assert safe.omega.sum() < 0 and not safe.held_back
        np.testing.assert_allclose(safe.omega, free.omega)
    else:  # outside d_safe: it stands, keeping only the turn
        assert safe.held_back and safe.omega.sum() == pytest.approx(0.0, abs=1e-12)
        assert safe.omega[1] - safe.omega[0] == pytest.approx(free.omega[1] - free.omega[0])


@pytest.mark.parametrize("gap", [0.149, 0.146])
@pytest.mark.parametrize("heading", [0.0, 0.3, -0.35])
@pytest.mark.parametrize("backing", [-2.0, -4.0])
def test_minimal_back_off_backs_just_to_the_d_safe_boundary(gap, heading, backing):
    # Already backing, the optimum keeps backing (its input-change penalty) past the boundary.
    p = MPCParams()
    own = np.array([0.0, 0.0, heading])
    lead = gap * np.array([math.cos(heading + 0.1), math.sin(heading + 0.1)])  # a little off the axis
    dist = math.hypot(*lead)
    steps = {}
    for mode in ("safety", "minimal"):
        ctrl = FollowerController(p, back_off=mode)
        ctrl.omega_prev = np.array([backing, backing])
        steps[mode] = ctrl.step(own, lead)
    safe, least = steps["safety"], steps["minimal"]
    assert least.held_back and not safe.held_back and least.omega.sum() < 0
    # Slower than the optimum, and with the optimum's turn.
    assert safe.omega.sum() < least.omega.sum() - 0.1
    assert least.omega[1] - least.omega[0] == pytest.approx(safe.omega[1] - safe.omega[0])
    # Eq. 13 at k = 0, straight motion along the heading: on the boundary, not past it.
    e = lead / dist
    step = p.r * p.Ts * least.omega.mean() * np.array([math.cos(heading), math.sin(heading)])
    assert float(e @ step) == pytest.approx(dist - p.d_safe, abs=1e-12)


def test_minimal_back_off_leaves_an_optimum_that_backs_no_faster_than_needed():
    # From a standstill the optimum backs exactly onto the boundary (Eq. 13 active): unchanged.
    for gap in (0.149, 0.146, 0.14):
        own, lead = lead_ahead(gap)
        least = FollowerController(MPCParams(), back_off="minimal").step(own, lead)
        safe = FollowerController(MPCParams(), back_off="safety").step(own, lead)
        assert not least.held_back and least.omega.sum() < 0
        np.testing.assert_array_equal(least.omega, safe.omega)


def test_minimal_back_off_stands_where_standing_is_safe():
    own, lead = lead_ahead(0.152)
    least = FollowerController(MPCParams(), back_off="minimal").step(own, lead)
    safe = FollowerController(MPCParams(), back_off="safety").step(own, lead)
    assert least.held_back and least.omega.sum() == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_array_equal(least.omega, safe.omega)


def test_brake_is_remembered_for_delay_compensation():
    p = MPCParams()
    ctrl = FollowerController(p)
    ctrl.step(*lead_ahead(0.3), now=0.0)
    assert ctrl.omega_prev.sum() > 0
    assert list(ctrl.brake(0.11)) == [0.0, 0.0]
    # A frame from before the brake is rolled forward by the command until 0.11 only.
    moved = ctrl.compensate(np.zeros(3), own_t=0.0, now=0.3)
    before = ctrl.compensate(np.zeros(3), own_t=0.0, now=0.11)
    np.testing.assert_allclose(moved, before)


def test_controller_node_robot_lists():
    from agents.common import robots_of

    assert robots_of("f1") == ["f1"] and robots_of("f1,f2, f3") == ["f1", "f2", "f3"]
    for bad in (None, "", "leader", "f0", "f1,f1", "g2"):
        with pytest.raises(ValueError):
            robots_of(bad)
