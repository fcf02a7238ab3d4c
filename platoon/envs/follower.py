"""``FollowerEnv``: one follower of a real run as a Gymnasium environment (issue 37).

The run is the one-process engine's (:class:`agents.local.LocalEngine`): the same nodes and the
same bytes as ``platoon run --engine local`` — the world's physics, the camera, the radio, every
other robot as the config says (hybrid MPC, the baseline, a user's class, the scripted leader)
— with one follower's decisions made by the caller, tick by tick.

* ``reset(seed=s)``: the config's scenario with ``sim.seed = s`` (as ``platoon run --seed s``);
* ``step(action)``: the wheel speeds (omega_L, omega_R) [rad/s] for one period, clipped to the
  follower's own ``mpc.omega_min``/``omega_max`` (the action space);
* observation: :func:`platoon.control.features.features` of the protocol's
  :class:`~platoon.control.protocol.Observation` (``info["observation"]`` holds it whole);
* reward: the ``[reward]`` section's weighted terms (:class:`platoon.problem.sections.RewardConfig`),
  from ground truth, each in ``info["reward_terms"]``;
* terminated on a collision in ground truth (any robot's); truncated at ``sim.duration``.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from agents.local import LocalEngine
from platoon.config import Config, apply_overrides, load_config
from platoon.control.features import FEATURES, features
from platoon.control.protocol import Decision, Observation
from platoon.io.messages import loads
from platoon.problem.chain import robot_names

__all__ = ["FollowerEnv", "GroundTruth", "as_config", "ground_truth_gap", "reward_terms"]


class FollowerEnv(gym.Env):
    """One follower of a run, learned (see the module docstring).

    Parameters
    ----------
    config : Config, str or Path, optional
        The run's config, or a TOML file or shipped name (default ``paper.toml``).
    robot : str, optional
        The learner (default the last follower).
    overrides : list of str, optional
        ``key=value`` settings over ``config`` (as ``--set``).
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        config: Config | str | Path | None = None,
        robot: str | None = None,
        overrides: list[str] | None = None,
    ) -> None:
        cfg = as_config(config, overrides)
        self.cfg = cfg
        self.robot = robot or f"f{cfg.platoon.followers}"
        if self.robot not in robot_names(cfg.platoon.followers)[1:]:
            raise ValueError(f"robot: {self.robot!r} is not a follower of this config")
        mine = cfg.for_robot(self.robot)
        self.params = mine.mpc_params()
        lo, hi = mine.mpc.omega_min, mine.mpc.omega_max
        self.action_space = gym.spaces.Box(np.float32(lo), np.float32(hi), shape=(2,), dtype=np.float32)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(len(FEATURES),), dtype=np.float32)
        self.truth = GroundTruth()
        self.engine = LocalEngine(
            cfg, record=False, drive=self.robot, log_level="WARNING", watch=self.truth.watch
        )
        self._obs: Observation | None = None
        self._omega = (0.0, 0.0)

    # ------------------------------------------------------------------ Gymnasium
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict]:
        """A new run of the scenario (``sim.seed = seed`` if given): the learner's first observation."""
        super().reset(seed=seed)
        self.truth.reset()
        self._omega = (0.0, 0.0)
        self._obs = self.engine.reset(seed)
        return self._vector(self._obs), {"observation": self._obs}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        """The learner's wheel speeds [rad/s] for one period; the next observation, reward, ends, info."""
        if self._obs is None:
            raise RuntimeError("step() before reset(), or after the episode's end")
        box = self.action_space
        assert isinstance(box, gym.spaces.Box)
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(2), box.low, box.high)
        omega = (float(a[0]), float(a[1]))
        d_des = self._d_des()
        obs = self.engine.step(Decision(omega, d_des, {}))
        terms = self._terms(omega, d_des)
        self._omega = omega
        reward = -sum(terms.values())
        terminated = self.truth.collided
        truncated = obs is None and not terminated
        self._obs = obs
        if terminated:
            self.engine.close()
            self._obs = None
        info = {"observation": obs, "reward_terms": terms}
        return self._vector(obs), float(reward), bool(terminated), bool(truncated), info

    def close(self) -> None:
        """End a run under way."""
        self.engine.close()

    # ------------------------------------------------------------------ pieces
    def _vector(self, obs: Observation | None) -> np.ndarray:
        if obs is None:
            return np.zeros(len(FEATURES), dtype=np.float32)
        return features(obs, self.params, self._d_des(), self.cfg.mpc.max_age)

    def _d_des(self) -> float:
        """The run's desired distance at the learner's last command (the spacing policy's)."""
        return float(self.params.desired_distance(self._omega))

    def _terms(self, omega: tuple[float, float], d_des: float) -> dict[str, float]:
        ahead = self._obs.predecessor if self._obs else ""
        gap = ground_truth_gap(self.truth.poses(), self.robot, ahead)
        return reward_terms(self.cfg.reward, self.params, gap, d_des, omega, self._omega, self.truth.collided)


def as_config(config: Config | str | Path | None, overrides: list[str] | None) -> Config:
    """The env's config: a Config (with ``overrides`` applied), or a file or shipped name loaded with them."""
    if isinstance(config, Config):
        return apply_overrides(config, overrides) if overrides else config
    return load_config(config, overrides or [])


class GroundTruth:
    """What an env reads of the run's ground truth as it is put (``LocalEngine``'s ``watch``).

    The newest ``world/poses`` message, decoded only when a reward needs it, and whether a
    collision happened.
    """

    def __init__(self) -> None:
        self.payload: bytes | None = None
        self.collided = False
        self.watch = {"world/poses": self._poses, "world/events": self._event}

    def reset(self) -> None:
        """A new run: nothing seen yet."""
        self.payload, self.collided = None, False

    def _poses(self, payload: bytes) -> None:
        self.payload = payload

    def _event(self, payload: bytes) -> None:
        if b'"collision"' in payload:
            self.collided = True

    def poses(self) -> dict[str, tuple[float, float, float]]:
        """Every robot's newest true pose (x, y, theta) [m, m, rad]."""
        if self.payload is None:
            return {}
        return {p["robot"]: (p["x"], p["y"], p["theta"]) for p in loads(self.payload)["poses"]}


def reward_terms(
    w: Any, p: Any, gap: float | None, d_des: float, omega: tuple[float, float],
    prev: tuple[float, float], collided: bool,
) -> dict[str, float]:  # fmt: skip
    """The ``[reward]`` section's weighted terms of one step (positive: the reward is minus their sum).

    ``w`` the weights (:class:`~platoon.problem.sections.RewardConfig`), ``p`` the follower's
    MPCParams, ``gap`` its true gap [m] (None: not known yet), ``omega``/``prev`` this and the
    last command [rad/s].
    """
    e = 0.0 if gap is None else gap - d_des
    dw = (omega[0] - prev[0]) ** 2 + (omega[1] - prev[1]) ** 2
    inside = gap is not None and gap < p.d_safe + p.margin
    return {
        "spacing": w.spacing * e * e,
        "domega": w.domega * dw,
        "safety": w.safety * float(inside),
        "collision": w.collision * float(collided),
    }


def ground_truth_gap(truth: dict[str, tuple[float, float, float]], robot: str, ahead: str) -> float | None:
    """The true distance [m] from ``robot`` to ``ahead`` (None when either has no pose yet)."""
    if robot not in truth or ahead not in truth:
        return None
    (x, y, _), (u, v, _) = truth[robot], truth[ahead]
    return math.hypot(u - x, v - y)
