"""A trained policy as a controller kind: ``controller.kind = "policy"`` (issue 37).

``controller.policy`` names its file (a per-robot key: ``robots.f3.controller.policy``; a
relative path is taken from the config file's folder, or the working folder for ``--set``).  The
file is a NumPy ``.npz`` — no learning framework is needed to run it:

* ``W0``, ``b0``, ``W1``, ``b1``, ... ``Wn``, ``bn``: the layers of a small multilayer
  perceptron, ``W0`` of shape (H0, len(FEATURES)), each hidden layer followed by ``tanh``, the last
  of shape (2, H): its output the wheel speeds (omega_L, omega_R) [rad/s]; one layer is a linear
  map;
* ``features`` (optional): the names of its inputs, which must be
  :data:`platoon.control.features.FEATURES` (a policy trained on other inputs is refused).

Its input is :func:`platoon.control.features.features` of each observation, the same vector the
environment (:mod:`platoon.envs`) trained it on; its output is clipped to the robot's own wheel
limits; its ``d_des`` is the run's spacing policy's.  Deterministic: a run of it replays exactly.
"""

from __future__ import annotations

import hashlib
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from platoon.config import Config
from platoon.control.features import FEATURES, features
from platoon.control.protocol import Decision, Observation
from platoon.errors import ConfigError

__all__ = ["PolicyController", "load_policy", "policy_source", "save_policy"]


def load_policy(path: str | Path) -> list[tuple[np.ndarray, np.ndarray]]:
    """The layers ``[(W, b), ...]`` of the policy file ``path``; a one-line :class:`ConfigError` else."""
    where = f"controller.policy {str(path)!r}"
    if not str(path):
        raise ConfigError('controller.kind = "policy" needs controller.policy, the policy file')
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: np.asarray(data[k]) for k in data.files}
    except FileNotFoundError:
        raise ConfigError(f"{where}: no such file") from None
    except (OSError, ValueError, zipfile.BadZipFile) as exc:
        raise ConfigError(f"{where}: not a NumPy .npz policy file ({exc})") from None
    names = arrays.pop("features", None)
    if names is not None and [str(n) for n in names.tolist()] != list(FEATURES):
        raise ConfigError(f"{where}: trained on other features than platoon.control.features.FEATURES")
    layers, width = [], len(FEATURES)
    for i in range(len(arrays) // 2):
        W, b = arrays.get(f"W{i}"), arrays.get(f"b{i}")
        if W is None or b is None or W.ndim != 2 or b.shape != (W.shape[0],) or W.shape[1] != width:
            got = "missing" if W is None or b is None else f"W{i} {W.shape}, b{i} {b.shape}"
            raise ConfigError(f"{where}: layer {i}: expected W{i} (n, {width}) and b{i} (n,), got {got}")
        if not (np.isfinite(W).all() and np.isfinite(b).all()):
            raise ConfigError(f"{where}: layer {i} is not finite")
        layers.append((W.astype(float), b.astype(float)))
        width = W.shape[0]
    if not layers or len(arrays) != 2 * len(layers) or width != 2:
        raise ConfigError(f"{where}: expected layers W0, b0, ... whose last has 2 outputs (omega_L, omega_R)")
    return layers


def save_policy(path: str | Path, layers: list[tuple[np.ndarray, np.ndarray]]) -> Path:
    """Write ``layers`` as a policy file (:func:`load_policy` reads it back)."""
    arrays: dict[str, Any] = {"features": np.array(FEATURES)}
    for i, (W, b) in enumerate(layers):
        arrays[f"W{i}"], arrays[f"b{i}"] = np.asarray(W, dtype=float), np.asarray(b, dtype=float)
    path = Path(path)
    with open(path, "wb") as f:
        np.savez(f, **arrays)
    return path


def policy_source(path: str | Path) -> dict[str, str]:
    """What the recording's ``nodes`` keep of a policy file: its path and sha256."""
    p = Path(path)
    try:
        return {"path": str(p.resolve()), "sha256": hashlib.sha256(p.read_bytes()).hexdigest()}
    except OSError:
        return {"path": str(p)}


class PolicyController:
    """A trained policy's follower (see the module docstring).

    Parameters
    ----------
    cfg : Config
        The robot's config (its ``controller.policy``, wheels, limits, spacing policy).
    robot : str
    rng : numpy.random.Generator
        Unused: the policy is deterministic.
    """

    uses_plans = True  # its features hold the predecessor's plan, where one is heard

    def __init__(self, cfg: Config, robot: str, rng: np.random.Generator | None = None) -> None:
        self.cfg, self.robot = cfg, robot
        self.params = cfg.mpc_params()
        self.layers = load_policy(cfg.controller.policy)
        self.omega = (0.0, 0.0)

    def action(self, vec: np.ndarray) -> np.ndarray:
        """The policy's wheel speeds [rad/s] for the feature vector ``vec``, unclipped."""
        x = np.asarray(vec, dtype=float)
        for i, (W, b) in enumerate(self.layers):
            x = W @ x + b
            if i < len(self.layers) - 1:
                x = np.tanh(x)
        return x

    def decide(self, obs: Observation) -> Decision:
        """The wheel command for ``obs.t``."""
        p = self.params
        d_des = float(p.desired_distance(self.omega))
        a = self.action(features(obs, p, d_des, self.cfg.mpc.max_age))
        wl, wr = (float(np.clip(w, p.omega_min, p.omega_max)) for w in a)
        self.omega = (wl, wr)
        return Decision((wl, wr), d_des, {})
