"""``FollowerEnv`` (issue 37): Gymnasium's own checker, fixed-seed determinism, and the real run.

The oracle for "the same nodes, the same bytes": an episode whose actions are the hybrid MPC's
own decisions on the env's observations records the same commands, byte for byte, as the run
``platoon run --engine local`` makes of that config and seed.
"""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import platoon.envs  # noqa: F401 - registers platoon/Follower-v0
from agents.local import LocalEngine
from platoon.config import load_config
from platoon.control.features import FEATURES
from platoon.control.registry import build
from platoon.envs import FollowerEnv

OVER = ["platoon.followers=3", "sim.duration=3.0"]


def test_gymnasiums_env_checker_passes():
    env = FollowerEnv("paper", overrides=OVER)
    check_env(env, skip_render_check=True)
    assert env.observation_space.shape == (len(FEATURES),) and env.action_space.high[0] == pytest.approx(
        2 * np.pi
    )
    env.close()


def test_make_by_id_and_a_robots_own_wheel_limits_bound_the_action():
    env = gymnasium.make(
        "platoon/Follower-v0", config="paper", overrides=[*OVER, "robots.f3.robot.omega_max=4"]
    )
    assert env.action_space.low.tolist() == [-4.0, -4.0] and env.action_space.high.tolist() == [4.0, 4.0]
    env.close()


def _episode(env: FollowerEnv, seed: int, policy) -> tuple[list, list]:
    vec, info = env.reset(seed=seed)
    vectors, rewards = [vec], []
    done = False
    while not done:
        vec, reward, terminated, truncated, info = env.step(policy(info["observation"]))
        vectors.append(vec)
        rewards.append(reward)
        done = terminated or truncated
    return vectors, rewards


def test_the_same_seed_gives_the_same_episode_twice():
    env = FollowerEnv("paper", overrides=OVER)

    def steady(obs):
        return np.array([3.0, 3.2], dtype=np.float32)

    a, b = _episode(env, 7, steady), _episode(env, 7, steady)
    assert all(np.array_equal(x, y) for x, y in zip(a[0], b[0])) and a[1] == b[1]
    c = _episode(env, 8, steady)
    assert not all(np.array_equal(x, y) for x, y in zip(a[0], c[0]))  # another seed, other noise
    assert len(a[1]) == round(3.0 / 0.11) and all(r <= 0 for r in a[1])
    env.close()


def test_an_episode_driven_by_the_mpcs_own_decisions_is_the_local_run_byte_for_byte():
    cfg = load_config("paper", [*OVER, "sim.seed=5"])
    env = FollowerEnv(cfg)
    mpc = build(cfg, "f3")
    _episode(env, 5, lambda obs: np.array(mpc.decide(obs).omega))
    mpc_cmds = env.engine.kept.messages.raw("platoon/" + env.engine.keys.run + "/cmd/f3")
    run = LocalEngine(cfg, record=False).run()
    assert run.ok
    recorded = run.kept.messages.raw("platoon/" + run.run + "/cmd/f3")
    assert [p for _, p in mpc_cmds] == [p for _, p in recorded] and len(recorded) == round(3.0 / 0.11)
    env.close()


def _make():
    return FollowerEnv("paper", overrides=OVER)


def test_an_async_vector_of_envs_steps_each_its_own_run():
    envs = gymnasium.vector.AsyncVectorEnv([_make, _make], context="fork")
    try:
        obs, _ = envs.reset(seed=[3, 4])
        assert obs.shape == (2, len(FEATURES))
        single = FollowerEnv("paper", overrides=OVER)
        mine, _ = single.reset(seed=4)
        assert np.array_equal(obs[1], mine)  # sub-env 1 is the run of seed 4
        for _ in range(5):
            action = np.array([[3.0, 3.1], [3.0, 3.1]], dtype=np.float32)
            obs, rewards, terminated, truncated, _ = envs.step(action)
            mine, r, *_ = single.step(action[1])
        assert np.array_equal(obs[1], mine) and rewards[1] == pytest.approx(r)
        single.close()
    finally:
        envs.close()
