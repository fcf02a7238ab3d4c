"""Issue 14: the measurement margin on Eq. 13 and the time-gap spacing policy."""

import math

import numpy as np
import pytest

from platoon.config import load_config
from platoon.control.controller import FollowerController
from platoon.control.mpc import HybridMPC
from platoon.errors import ConfigError
from platoon.problem.params import MPCParams
from platoon.problem.tracking import tracking_data


@pytest.mark.parametrize("name", ["margin", "headway"])
@pytest.mark.parametrize("bad", [-0.001, math.nan, "1"])
def test_margin_and_headway_are_checked(name, bad):
    with pytest.raises(ValueError, match=name):
        MPCParams(**{name: bad})


def test_desired_distance_grows_with_own_forward_speed_only():
    p = MPCParams(margin=0.01, headway=0.5)
    base = p.d_safe + 0.01 + p.eps
    assert p.safe_distance == pytest.approx(p.d_safe + 0.01)
    assert p.desired_distance((0.0, 0.0)) == pytest.approx(base)
    assert p.desired_distance((-3.0, -3.0)) == pytest.approx(base)  # backing: clipped at v = 0
    v = 0.5 * p.r * (2.0 + 4.0)
    assert p.desired_distance((2.0, 4.0)) == pytest.approx(base + 0.5 * v)


@pytest.mark.parametrize("margin, headway", [(0.0, 0.0), (0.012, 0.0), (0.012, 1.0)])
def test_reference_and_safety_points_sit_where_the_policy_says(margin, headway):
    p = MPCParams(margin=margin, headway=headway)
    w_prev = (3.0, 5.0)
    leader = np.array([[0.4, 0.1], [0.41, 0.12]])
    data = tracking_data(p, np.array([0.0, 0.0, 0.0, *w_prev]), leader)
    v = 0.5 * p.r * sum(w_prev)
    for k in range(2):
        e = leader[k] / np.hypot(*leader[k])
        np.testing.assert_allclose(data.pc[k], leader[k] - (p.d_safe + margin) * e, atol=1e-15)
        np.testing.assert_allclose(
            data.ref[k, :2], leader[k] - (p.d_safe + margin + p.eps + headway * v) * e, atol=1e-15
        )


def test_margin_keeps_the_predicted_gap_at_d_safe_plus_margin():
    # A predecessor standing 0.17 m ahead: with a 3 cm margin the optimum backs off to 0.18.
    p = MPCParams(margin=0.03)
    sol = HybridMPC(p).solve(np.zeros(5), np.array([[0.17, 0.0], [0.17, 0.0]]))
    assert sol.feasible and sol.omega[0].sum() < 0
    gap_next = 0.17 - sol.states[1, 0]
    assert gap_next >= p.safe_distance - 1e-9


def test_back_off_uses_the_tightened_distance():
    # 0.16 m is outside d_safe + eps: without a margin the follower closes in; with 15 mm it is
    # inside d_safe + margin, Eq. 13 demands backing, and the back-off rule may not stand there
    # (it would park inside the tightened set): it backs onto the tightened boundary.
    p = MPCParams(margin=0.015)
    own, lead = np.zeros(3), np.array([0.16, 0.0])
    plain = FollowerController(MPCParams(), back_off="minimal").step(own, lead)
    tight = FollowerController(p, back_off="minimal").step(own, lead)
    assert plain.omega.sum() > 0
    assert tight.omega.sum() < 0
    step = p.r * p.Ts * tight.omega.mean()
    assert 0.16 - step >= p.safe_distance - 1e-9


def test_auto_margin_follows_the_camera_formula():
    cfg = load_config(None, ["mpc.margin=auto", "platoon.followers=1"])
    cam = cfg.camera
    # Hand figures for the default camera: 1.6 x 1.2 m over 640 x 480 px -> 2.5 mm pixels.
    pixels = math.hypot(0.0025, 0.0025)
    error = pixels + 3 * math.sqrt(2) * cam.noise_pos
    age = cam.latency + 1 / cam.fps
    assert cfg.sensing_margin() == pytest.approx(error * (1 + age / cfg.mpc.Ts))
    assert cfg.mpc_params().margin == pytest.approx(cfg.sensing_margin())
    # Finer pixels, no noise: smaller; a longer chain (bigger field, same pixel count): larger.
    fine = load_config(None, ["mpc.margin=auto", "camera.noise_pos=0", "camera.width_px=6400"])
    assert fine.sensing_margin() < cfg.sensing_margin()
    assert cfg.replace("platoon.followers", 20).sensing_margin() > cfg.sensing_margin()
    # "always" lets a predecessor back at full speed for the frame age.
    always = cfg.replace("mpc.back_off", "always")
    assert always.sensing_margin() == pytest.approx(error + cfg.robot.r * cfg.mpc.omega_max * age)


def test_config_keys_of_the_policy():
    assert load_config(None).mpc.margin == "auto"  # paper.toml
    for name in ("paper_fig6_7", "paper_fig8_9", "paper_fig10_11"):
        assert load_config(name).mpc_params().margin == 0.0
    tg = load_config("time_gap")
    assert tg.platoon.spacing == "time_gap" and tg.mpc_params().headway == tg.platoon.headway > 0
    # constant spacing ignores a headway; numbers and "auto" only.
    assert load_config(None, ["platoon.headway=2"]).mpc_params().headway == 0.0
    assert load_config(None, ["mpc.margin=0.004"]).mpc_params().margin == pytest.approx(0.004)
    for bad in ("mpc.margin=-1", "mpc.margin=big", "platoon.spacing=elastic", "platoon.headway=-0.5"):
        with pytest.raises(ConfigError, match=bad.split("=")[0]):
            load_config(None, [bad])
