import numpy as np
import pytest

from platoon.analysis.identity import run_channels
from platoon.config import load_config
from platoon.control.controller import FollowerController, predict_leader, to_moving_frame
from platoon.problem.leader import PROFILES
from platoon.problem.params import MPCParams


def test_paper_scenario_follower_settles_behind_leader(run_local):
    cfg = load_config()
    res, summary = run_local(cfg)
    p, m = cfg.mpc_params(), summary["followers"]["f1"]
    assert m["min_gap_m"] >= p.d_safe  # never closer than d_safe, in ground truth
    assert abs(m["final_gap_m"] - p.desired_distance((0.0, 0.0))) < 0.02
    assert m["max_abs_omega"] <= p.omega_max + 1e-12 and m["infeasible_steps"] == 0
    # The leader moved about a metre and the follower came along.
    f1 = res.kept.topic("world/f1/pose")
    assert np.hypot(f1[-1]["x"] - f1[0]["x"], f1[-1]["y"] - f1[0]["y"]) > 0.8


@pytest.mark.slow
def test_three_followers_chain_and_keep_their_gaps(run_local):
    cfg = load_config(overrides=["platoon.followers=3", "leader.profile=stop_and_go"])
    res, summary = run_local(cfg)
    p = cfg.mpc_params()
    assert res.kept.robots("cmd") == ["leader", "f1", "f2", "f3"]
    # Each controller holds its predecessor's last position, which backs up now and then in
    # stop-and-go, and the PWA model is off the exact plant by millimetres: the 5 mm allowance
    # of the platoon tests.
    gaps = [m["min_gap_m"] for m in summary["followers"].values()]
    assert min(gaps) >= p.d_safe - 0.005
    final = [m["final_gap_m"] for m in summary["followers"].values()]
    np.testing.assert_allclose(final, p.desired_distance((0.0, 0.0)), atol=0.02)


def test_a_run_is_deterministic(run_local):
    cfg = load_config(overrides=["sim.duration=5.0", "platoon.followers=2"])
    (a, _), (b, _) = run_local(cfg), run_local(cfg)
    assert run_channels(a.kept) == run_channels(b.kept)


def test_leader_profiles_stay_within_wheel_limits():
    p = MPCParams()
    for prof in PROFILES.values():
        for t in np.arange(0, prof.duration + 1, 0.01):
            assert max(abs(w) for w in prof.wheels(t, p.r, p.l)) <= p.omega_max
        assert prof.wheels(prof.duration + 0.5, p.r, p.l) == (0.0, 0.0)


def test_moving_frame_and_prediction():
    pose = np.array([1.0, 2.0, np.pi / 2])
    np.testing.assert_allclose(to_moving_frame(pose, np.array([[1.0, 3.0]])), [[1.0, 0.0]], atol=1e-12)
    hold = predict_leader("hold", 3, 0.1, np.array([1.0, 1.0]), np.array([1.0, 0.0]))
    np.testing.assert_allclose(hold, [[1, 1]] * 3)
    cv = predict_leader("constant_velocity", 2, 0.1, np.array([1.0, 1.0]), np.array([1.0, 0.0]), 0.05)
    np.testing.assert_allclose(cv, [[1.15, 1.0], [1.25, 1.0]])


def test_delay_compensation_rolls_own_pose_forward():
    ctrl = FollowerController(MPCParams())
    ctrl.record_command(0.0, np.array([4.0, 4.0]))
    pose = ctrl.compensate(np.array([0.0, 0.0, 0.0]), own_t=0.0, now=0.05)
    np.testing.assert_allclose(pose, [0.0205 * 4 * 0.05, 0.0, 0.0], atol=1e-12)
    off = FollowerController(MPCParams(), delay_compensation=False)
    np.testing.assert_allclose(off.compensate(np.zeros(3), 0.0, 0.05), 0.0)
