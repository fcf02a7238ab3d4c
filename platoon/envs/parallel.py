"""``PlatoonParallelEnv``: every follower of a real run an agent, a PettingZoo ``ParallelEnv`` (issue 37).

The same run, observation and reward as :class:`platoon.envs.FollowerEnv`, for each agent at
once: each tick every agent's observation, then every agent's wheel speeds.  The leader and any
follower not listed as an agent run as the config says.  A collision in ground truth ends the
episode for every agent (terminated); the run's end truncates it.  A config with maneuvers is
refused (the chain, and so the agents' predecessors, would change under them).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from pettingzoo import ParallelEnv

from agents.local import LocalEngine
from platoon.config import Config
from platoon.control.features import FEATURES, features
from platoon.control.protocol import Decision, Observation
from platoon.envs.follower import GroundTruth, as_config, ground_truth_gap, reward_terms
from platoon.problem.chain import predecessor, robot_names

__all__ = ["PlatoonParallelEnv"]


class PlatoonParallelEnv(ParallelEnv):
    """Every follower (or those in ``agents``) of a run, learned together (see the module docstring).

    Parameters
    ----------
    config : Config, str or Path, optional
        The run's config, or a TOML file or shipped name (default ``paper.toml``).
    agents : list of str, optional
        The learners (default every follower).
    overrides : list of str, optional
        ``key=value`` settings over a named ``config`` (as ``--set``).
    """

    metadata = {"name": "platoon_parallel_v0", "render_modes": []}

    def __init__(
        self, config: Config | str | Path | None = None, agents: list[str] | None = None,
        overrides: list[str] | None = None,
    ) -> None:  # fmt: skip
        cfg = as_config(config, overrides)
        if cfg.events:
            raise ValueError("PlatoonParallelEnv: a config with maneuvers ([[events]]) is not supported")
        self.cfg = cfg
        followers = robot_names(cfg.platoon.followers)[1:]
        self.possible_agents = list(agents or followers)
        stray = [a for a in self.possible_agents if a not in followers]
        if stray:
            raise ValueError(f"agents: {', '.join(stray)} not followers of this config")
        self.agents: list[str] = []
        self.params = {a: cfg.for_robot(a).mpc_params() for a in self.possible_agents}
        self._actions = {
            a: gym.spaces.Box(np.float32(p.omega_min), np.float32(p.omega_max), shape=(2,), dtype=np.float32)
            for a, p in self.params.items()
        }
        self._observations = gym.spaces.Box(-np.inf, np.inf, shape=(len(FEATURES),), dtype=np.float32)
        self.truth = GroundTruth()
        drive = tuple(self.possible_agents)
        self.engine = LocalEngine(cfg, record=False, drive=drive, log_level="WARNING", watch=self.truth.watch)
        self._obs: dict[str, Observation] = {}
        self._omega: dict[str, tuple[float, float]] = {}

    def observation_space(self, agent: str) -> gym.spaces.Box:
        """The feature vector (:data:`platoon.control.features.FEATURES`)."""
        return self._observations

    def action_space(self, agent: str) -> gym.spaces.Box:
        """The agent's wheel speeds [rad/s], within its own limits."""
        return self._actions[agent]

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        """A new run (``sim.seed = seed`` if given): each agent's first observation and info."""
        self.truth.reset()
        self._omega = {a: (0.0, 0.0) for a in self.possible_agents}
        self._obs = self.engine.reset_all(seed)
        self.agents = [a for a in self.possible_agents if a in self._obs]
        return {a: self._vector(a) for a in self.agents}, {
            a: {"observation": self._obs[a]} for a in self.agents
        }

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        """Every agent's wheel speeds for one period: observations, rewards, ends and infos by agent."""
        decisions, omegas = {}, {}
        for a in self.agents:
            box = self._actions[a]
            w = np.clip(np.asarray(actions[a], dtype=np.float64).reshape(2), box.low, box.high)
            omegas[a] = (float(w[0]), float(w[1]))
            decisions[a] = Decision(omegas[a], self._d_des(a), {})
        before = dict(self._obs)
        self._obs = self.engine.step_all(decisions) if self.agents else {}
        truth = self.truth.poses()
        rewards, terms = {}, {}
        for a in self.agents:
            terms[a] = self._terms(a, truth, before[a].predecessor, omegas[a])
            rewards[a] = -float(sum(terms[a].values()))
            self._omega[a] = omegas[a]
        over = not self._obs
        terminated = {a: self.truth.collided for a in self.agents}
        truncated = {a: over and not self.truth.collided for a in self.agents}
        obs = {a: self._vector(a) for a in self.agents}
        infos = {a: {"observation": self._obs.get(a), "reward_terms": terms[a]} for a in self.agents}
        if self.truth.collided or over:
            self.engine.close()
            self.agents = []
        return obs, rewards, terminated, truncated, infos

    def close(self) -> None:
        """End a run under way."""
        self.engine.close()

    def _d_des(self, a: str) -> float:
        return float(self.params[a].desired_distance(self._omega.get(a, (0.0, 0.0))))

    def _vector(self, a: str) -> np.ndarray:
        obs = self._obs.get(a)
        if obs is None:
            return np.zeros(len(FEATURES), dtype=np.float32)
        return features(obs, self.params[a], self._d_des(a), self.cfg.mpc.max_age)

    def _terms(self, a: str, truth: dict, ahead: str, omega: tuple[float, float]) -> dict[str, float]:
        gap = ground_truth_gap(truth, a, ahead or predecessor(a))
        prev = self._omega[a]
        return reward_terms(
            self.cfg.reward, self.params[a], gap, self._d_des(a), omega, prev, self.truth.collided
        )
