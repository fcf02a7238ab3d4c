import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from platoon.problem.model import (
    augmented_matrices,
    euler_step,
    exact_step,
    max_mode_jump,
    mld_step,
    mode_angle,
    mode_of,
    mode_region,
    paper_index,
    pwa_input_matrix,
    pwa_step,
)

R, L_W, TS, L = 0.0205, 0.053, 0.11, 8


def test_mode_angles_and_regions_follow_eq5():
    for i in range(1, L + 1):
        assert mode_angle(i, L) == pytest.approx((2 * math.pi * i - L * math.pi) / L)
        lo, hi = mode_region(i, L)
        assert lo == pytest.approx((2 * math.pi * i - (L + 1) * math.pi) / L)
        assert hi == pytest.approx((2 * math.pi * i - (L - 1) * math.pi) / L)
    # The regions cover one turn, [-pi + pi/L, pi + pi/L).
    assert mode_region(1, L)[0] == pytest.approx(-math.pi + math.pi / L)
    assert mode_region(L, L)[1] == pytest.approx(math.pi + math.pi / L)


@given(st.floats(-20, 20, allow_nan=False))
def test_mode_of_holds_theta_and_paper_index_wraps(theta):
    j = mode_of(theta, L)
    lo, hi = mode_region(j, L)
    assert lo <= theta < hi + 1e-12
    assert 1 <= paper_index(j, L) <= L
    # The same heading one turn on is the same paper mode.
    assert paper_index(mode_of(theta + 2 * math.pi, L), L) == paper_index(j, L)


def test_heading_zero_is_the_middle_mode():
    assert mode_of(0.0, L) == L // 2
    assert mode_angle(L // 2, L) == 0.0


@pytest.mark.parametrize("i", range(1, L + 1))
def test_pwa_step_is_euler_step_at_linearisation_point(i):
    rng = np.random.default_rng(i)
    th = mode_angle(i, L)
    for _ in range(20):
        pose = np.array([*rng.uniform(-1, 1, 2), th])
        w = rng.uniform(-2 * math.pi, 2 * math.pi, 2)
        np.testing.assert_allclose(
            pwa_step(pose, w, L, TS, R, L_W), euler_step(pose, w, TS, R, L_W), atol=1e-15
        )


def test_pwa_error_against_exact_step_within_spec_bound():
    """Straight driving: error = r|w|Ts * 2 sin(|theta - theta_i|/2) <= r w_max Ts 2 sin(pi/2L)."""
    w_max = 2 * math.pi
    bound = R * w_max * TS * 2 * math.sin(math.pi / (2 * L))
    assert bound == pytest.approx(5.5e-3, abs=1e-4)  # the figure in docs/design.md
    worst = 0.0
    for i in range(1, L + 1):
        lo, hi = mode_region(i, L)
        for th in np.linspace(lo, hi, 201, endpoint=False):
            for w in (w_max, -w_max, 3.0):
                pose = np.array([0.2, -0.1, th])
                err = np.linalg.norm(
                    pwa_step(pose, [w, w], L, TS, R, L_W)[:2] - exact_step(pose, [w, w], TS, R, L_W)[:2]
                )
                expect = R * abs(w) * TS * 2 * math.sin(abs(th - mode_angle(i, L)) / 2)
                assert err == pytest.approx(expect, abs=1e-12)
                worst = max(worst, err)
    assert worst <= bound + 1e-12
    assert worst > 0.99 * bound  # the bound is reached at a region's edge


def test_pwa_error_with_turning_stays_within_bound_plus_euler_error():
    rng = np.random.default_rng(7)
    w_max = 2 * math.pi
    bound = R * w_max * TS * 2 * math.sin(math.pi / (2 * L))
    for _ in range(2000):
        th = rng.uniform(-math.pi, math.pi)
        w = rng.uniform(-w_max, w_max, 2)
        pose = np.array([0.0, 0.0, th])
        v, yaw = 0.5 * R * (w[0] + w[1]), R / L_W * (w[1] - w[0])
        euler_err = abs(v) * abs(yaw) * TS**2 / 2
        err = np.linalg.norm(pwa_step(pose, w, L, TS, R, L_W)[:2] - exact_step(pose, w, TS, R, L_W)[:2])
        assert err <= bound + euler_err + 1e-12


def test_exact_step_integrates_eq4():
    """Fine Euler integration converges to the exact step, turning or not."""
    for w in ([3.0, 5.0], [4.0, 4.0], [-2.0, 6.0]):
        pose = np.array([0.1, 0.2, 0.3])
        fine = pose.copy()
        for _ in range(20000):
            fine = euler_step(fine, w, TS / 20000, R, L_W)
        np.testing.assert_allclose(exact_step(pose, w, TS, R, L_W), fine, atol=1e-6)


def test_augmented_model_matches_pwa_step():
    A, Bp = augmented_matrices(3, L, TS, R, L_W)
    q = np.array([0.1, 0.2, mode_angle(3, L), 1.0, 2.0])
    u = np.array([0.5, -0.25])
    nxt = A @ q + Bp @ u
    np.testing.assert_allclose(nxt[3:], q[3:] + u)
    np.testing.assert_allclose(nxt[:3], q[:3] + pwa_input_matrix(3, L, TS, R, L_W) @ (q[3:] + u))


def test_max_mode_jump_for_table1_and_others():
    assert max_mode_jump(8, TS, R, L_W, -2 * math.pi, 2 * math.pi) == 1
    # Faster wheels or longer steps allow larger jumps: m = ceil(dtheta_max L / 2pi).
    dth = 0.5 * R / L_W * 40 * math.pi
    assert max_mode_jump(8, 0.5, R, L_W, -20 * math.pi, 20 * math.pi) == math.ceil(dth * 8 / (2 * math.pi))


def _mld_feasible(step, q, u, delta, z, tol=1e-12):
    lhs = step.E2 @ delta + step.E3 @ z
    rhs = step.E1 @ u + step.E4 @ q + step.E5
    return bool(np.all(lhs <= rhs + tol))


@settings(max_examples=200, deadline=None)
@given(
    st.floats(-math.pi, math.pi),
    st.floats(-6.28, 6.28),
    st.floats(-6.28, 6.28),
    st.floats(-3, 3),
    st.floats(-3, 3),
)
def test_mld_step_reproduces_pwa_and_excludes_other_modes(theta, wl, wr, ul, ur):
    w_prev = np.array([wl, wr])
    u = np.array([ul, ur])
    w = np.clip(w_prev + u, -2 * math.pi, 2 * math.pi)
    u = w - w_prev
    j = mode_of(theta, L)
    cands = tuple(range(j - 1, j + 2))
    step = mld_step(cands, (theta - 0.1, theta + 0.1), L, TS, R, L_W, -2 * math.pi, 2 * math.pi)
    q = np.array([0.3, -0.2, theta, wl, wr])
    for c, jc in enumerate(cands):
        delta = np.zeros(3)
        delta[c] = 1.0
        z = np.zeros(6)
        z[2 * c : 2 * c + 2] = pwa_input_matrix(jc, L, TS, R, L_W)[:2] @ w
        lo, hi = mode_region(jc, L)
        assert _mld_feasible(step, q, u, delta, z) == (lo <= theta <= hi)
        if jc == j:
            nxt = step.A @ q + step.B1 @ u + step.B2 @ delta + step.B3 @ z
            np.testing.assert_allclose(nxt[:3], pwa_step(q[:3], w, L, TS, R, L_W), atol=1e-14)
            np.testing.assert_allclose(nxt[3:], w)
            # z must equal delta * B w: any other z breaks the inequalities.
            bad = z.copy()
            bad[2 * c] += 1e-3
            assert not _mld_feasible(step, q, u, delta, bad)


def test_the_compiled_roll_takes_the_modes_and_angles_of_the_model():
    """roll (compiled, cached) uses model.mode_of and mode_angle: the same answers, to the bit."""
    from platoon.problem.compiled import roll

    rng = np.random.default_rng(3)
    h, k = 0.5 * 0.0205 * 0.11, 0.0205 / 0.053 * 0.11
    for _ in range(200):
        q0 = np.array([*rng.uniform(-1, 1, 2), rng.uniform(-10, 10), 0.0, 0.0])
        omega = rng.uniform(-2 * math.pi, 2 * math.pi, (3, 2))
        states, seq, _ = roll(q0, omega, np.zeros(0, dtype=np.int64), h, k, L)
        x, y, th = q0[:3]
        for step in range(3):
            j = mode_of(th, L)
            assert seq[step] == j
            a = mode_angle(j, L)
            v = h * (omega[step, 0] + omega[step, 1])
            x, y, th = x + v * math.cos(a), y + v * math.sin(a), th + k * (omega[step, 1] - omega[step, 0])
            assert (states[step + 1] == np.array([x, y, th])).all()
