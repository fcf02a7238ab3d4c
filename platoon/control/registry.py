"""Which follower controllers there are, and building the one a run names (``controller.kind``).

A kind is one of

* a shipped name: ``"hybrid_mpc"`` (the paper's controller, the default), ``"pure_pursuit"``
  (the baseline, :mod:`platoon.control.baseline`), ``"policy"`` (a trained policy's file) or
  ``"ros2"`` (commanded by a ROS 2 node, :mod:`platoon.control.remote`);
* a name an installed package registers in the entry-point group ``platoon.controllers``
  (``[project.entry-points."platoon.controllers"] my_ctrl = "my_pkg.ctrl:MyController"``);
* ``"package.module:Class"``, a class importable from ``sys.path``.

Each must meet :mod:`platoon.control.protocol`.  :func:`resolve` imports it and checks it, so a
run can refuse a wrong kind before any process starts.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import sys
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from platoon.config import Config
from platoon.control.baseline import PurePursuit
from platoon.control.controller import HybridMPCPolicy
from platoon.control.leaders import check_path_clear, leader_path
from platoon.control.policy import PolicyController, load_policy
from platoon.control.protocol import FollowerPolicy, missing_methods
from platoon.control.remote import RosDriven
from platoon.errors import ConfigError
from platoon.problem.chain import follower_index, robot_names

__all__ = [
    "BUILTIN", "GROUP", "available", "build", "check_plugins", "load_from", "plan_warnings", "policy_rng",
    "resolve", "is_shipped", "source_of",
]  # fmt: skip

#: The controllers shipped with platoon, by kind.
BUILTIN: dict[str, type] = {
    "hybrid_mpc": HybridMPCPolicy,
    "pure_pursuit": PurePursuit,
    "policy": PolicyController,
    "ros2": RosDriven,
}

#: The entry-point group an installed package registers its controllers in.
GROUP = "platoon.controllers"


def _entry_points() -> dict[str, metadata.EntryPoint]:
    return {ep.name: ep for ep in metadata.entry_points(group=GROUP)}


def available() -> dict[str, str]:
    """Every named kind (shipped and registered) and where its class comes from."""
    out = {name: f"{cls.__module__}:{cls.__qualname__} (shipped)" for name, cls in BUILTIN.items()}
    for name, ep in sorted(_entry_points().items()):
        dist = ep.dist.name if ep.dist is not None else "?"
        out.setdefault(name, f"{ep.value} (entry point of {dist})")
    return out


def is_shipped(kind: str) -> bool:
    """Whether ``kind`` names a controller shipped with platoon."""
    return kind in BUILTIN


def _load(kind: str) -> Any:
    """The object ``kind`` names; :class:`ConfigError` (one line) when there is none."""
    if kind in BUILTIN:
        return BUILTIN[kind]
    eps = _entry_points()
    if kind in eps:
        try:
            return eps[kind].load()
        except Exception as exc:  # a broken plug-in: say which and why, in one line
            raise ConfigError(
                f"controller.kind {kind!r}: entry point {eps[kind].value} fails to load: {exc}"
            ) from None
    module, sep, name = kind.partition(":")
    if not sep or not module or not name:
        known = ", ".join(sorted(set(BUILTIN) | set(eps)))
        raise ConfigError(
            f'controller.kind: unknown kind {kind!r}; known: {known}, or "package.module:Class"'
        )
    try:
        mod = importlib.import_module(module)
    except Exception as exc:
        raise ConfigError(f"controller.kind {kind!r}: cannot import {module}: {exc}") from None
    obj: Any = mod
    for part in name.split("."):
        obj = getattr(obj, part, None)
        if obj is None:
            raise ConfigError(f"controller.kind {kind!r}: {module} has no {name}")
    return obj


def source_of(kind: str) -> dict[str, str]:
    """Where a user's controller class comes from: its module's file, sha256, package and version.

    Empty for a shipped kind.  ``package``/``package_version`` name the installed distribution
    that provides the module's top-level package, if one does (a module on ``PYTHONPATH``:
    none).  What the recording's ``nodes`` keep of the controller's code (issue 36).
    """
    if kind in BUILTIN:
        return {}
    module = sys.modules.get(resolve(kind).__module__)
    path = getattr(module, "__file__", None)
    if not path:
        return {}
    out = {"path": str(Path(path).resolve())}
    try:
        out["sha256"] = hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except OSError:
        pass
    top = (getattr(module, "__name__", "") or "").split(".")[0]
    dists = metadata.packages_distributions().get(top, [])
    if dists:
        out["package"] = dists[0]
        try:
            out["package_version"] = metadata.version(dists[0])
        except metadata.PackageNotFoundError:
            pass
    return out


def load_from(kind: str, path: str) -> None:
    """Make ``kind``'s module importable from the file ``path`` (a recording's, when it moved).

    The module is loaded under its own name from that file, so :func:`resolve` finds it.
    """
    module = kind.partition(":")[0]
    spec = importlib.util.spec_from_file_location(module, path)
    if spec is None or spec.loader is None:
        raise ConfigError(f"controller.kind {kind!r}: cannot load {path}")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[module] = mod
    try:
        spec.loader.exec_module(mod)
    except Exception as exc:
        del sys.modules[module]
        raise ConfigError(
            f"controller.kind {kind!r}: loading {path} raised {type(exc).__name__}: {exc}"
        ) from None


def resolve(kind: str) -> type[FollowerPolicy]:
    """The controller class of ``kind``, checked against the protocol (:class:`ConfigError` else)."""
    cls = _load(kind)
    if not isinstance(cls, type):
        raise ConfigError(f"controller.kind {kind!r} is not a class")
    missing = missing_methods(cls)
    if missing:
        raise ConfigError(
            f"controller.kind {kind!r}: {cls.__qualname__} does not meet the controller protocol "
            f"(no {', '.join(missing)} method)"
        )
    return cls


def check_plugins(cfg: Config) -> None:
    """Whether the run's plug-ins build; :class:`ConfigError` (one line) if not.

    ``controller.kind`` resolves to a class that meets the protocol and ``leader.profile`` to a
    leader path (its waypoints read and checked).
    """
    for kind in sorted({cfg.for_robot(f).controller.kind for f in robot_names(cfg.platoon.followers)[1:]}):
        resolve(kind)
    for f in robot_names(cfg.platoon.followers)[1:]:  # each trained policy's file, read and checked
        mine = cfg.for_robot(f).controller
        if mine.kind == "policy":
            try:
                load_policy(mine.policy)
            except ConfigError as exc:
                raise ConfigError(f"{f}: {exc}") from None
    check_path_clear(cfg, leader_path(cfg))


def plan_warnings(cfg: Config) -> list[str]:
    """One line per controller kind that hears plans over the radio but does not say it uses them.

    A kind says so with a class attribute ``uses_plans = True`` (the shipped ones do); one that
    does not runs on the camera alone, whatever the radio delivers (its ``obs.extra["plans"]``).
    """
    out = []
    hearing = cfg.listening()
    kinds: dict[str, list[str]] = {}
    for robot in hearing:
        kinds.setdefault(cfg.for_robot(robot).controller.kind, []).append(robot)
    for kind, robots in sorted(kinds.items()):
        if not getattr(resolve(kind), "uses_plans", False):
            out.append(
                f"{', '.join(robots)} hear{'s' if len(robots) == 1 else ''} plans over the radio, but "
                f"controller {kind} does not say it uses them (uses_plans = True): the camera alone steers it"
            )
    return out


def policy_rng(cfg: Config, robot: str) -> np.random.Generator:
    """The random generator of ``robot``'s controller: seeded by the run's seed and the robot."""
    return np.random.default_rng([cfg.sim.seed, follower_index(robot), 0x7C0])


def build(cfg: Config, robot: str, **kwargs: Any) -> FollowerPolicy:
    """``robot``'s controller of the kind ``cfg.controller.kind`` names.

    ``kwargs`` (e.g. ``time_budget``) go to the hybrid MPC only.
    """
    mine = cfg.for_robot(robot)  # its own wheels, limits, tuning and kind
    cls = resolve(mine.controller.kind)
    if cls is HybridMPCPolicy:
        return HybridMPCPolicy(mine, robot, policy_rng(cfg, robot), **kwargs)
    return cls(mine, robot, policy_rng(cfg, robot))
