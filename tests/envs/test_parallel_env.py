"""``PlatoonParallelEnv`` (issue 37): PettingZoo's own API test, and every agent driven is the real run."""

from __future__ import annotations

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

from agents.local import LocalEngine
from platoon.config import load_config
from platoon.control.registry import build
from platoon.envs import PlatoonParallelEnv

OVER = ["platoon.followers=3", "sim.duration=3.0"]


def test_pettingzoos_parallel_api_test_passes():
    env = PlatoonParallelEnv("paper", overrides=OVER)
    parallel_api_test(env, num_cycles=40)
    env.close()


def test_every_agent_driven_by_its_mpc_is_the_local_run_byte_for_byte():
    cfg = load_config("paper", [*OVER, "sim.seed=6"])
    env = PlatoonParallelEnv(cfg)
    mpcs = {a: build(cfg, a) for a in env.possible_agents}
    _, infos = env.reset(seed=6)
    steps = 0
    while env.agents:
        actions = {a: np.array(mpcs[a].decide(infos[a]["observation"]).omega) for a in env.agents}
        _, rewards, terminated, truncated, infos = env.step(actions)
        steps += 1
        assert set(rewards) == set(actions) and all(r <= 0 for r in rewards.values())
    assert steps == round(3.0 / 0.11) and not any(terminated.values()) and all(truncated.values())
    run = LocalEngine(cfg, record=False).run()
    for a in env.possible_agents:
        mine = [p for _, p in env.engine.kept.messages.raw(f"platoon/{env.engine.keys.run}/cmd/{a}")]
        assert mine == [p for _, p in run.kept.messages.raw(f"platoon/{run.run}/cmd/{a}")], a


def test_a_config_with_maneuvers_is_refused():
    with pytest.raises(ValueError, match="maneuvers"):
        PlatoonParallelEnv("maneuvers")
