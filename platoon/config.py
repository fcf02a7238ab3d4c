"""Run configuration: typed, frozen sections loaded strictly from TOML.

Every key has a type and, where it matters, a range; an unknown key, a wrong type or an
out-of-range value raises :class:`ConfigError` naming the file, the dotted key and what was
expected.  ``--set key=value`` overrides use the same path and the same checks.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from platoon.errors import ConfigError
from platoon.problem.chain import robot_names
from platoon.problem.faults import Fault, faults_from
from platoon.problem.layout import measurement_margin, start_poses
from platoon.problem.leader import PROFILES, registered_leaders
from platoon.problem.maneuvers import Event, Schedule, events_from
from platoon.problem.obstacles import obstacles_from
from platoon.problem.params import (
    AVOID,
    BACK_OFF,
    BACKENDS,
    PREDICTIONS,
    REFERENCES,
    SPACINGS,
    MPCParams,
    one_of,
)
from platoon.problem.radio import TOPOLOGIES, Link, listening
from platoon.problem.sections import (
    ENGINES,
    FITS,
    FOLLOWERS_ONLY,
    PER_ROBOT,
    UNITS,
    CameraConfig,
    ControllerConfig,
    LeaderConfig,
    MPCConfig,
    PlatoonConfig,
    RadioConfig,
    RewardConfig,
    RobotConfig,
    RunConfig,
    SimConfig,
    StartConfig,
    WorldConfig,
    coerce,
)
from platoon.shipped import CONFIG_DIR, resolve_config

__all__ = [
    "ConfigError",
    "Config",
    "load_config",
    "config_from_dict",
    "apply_overrides",
    "check_robots",
    "PER_ROBOT",
    "parse_override",
    "config_hash",
    "config_differences",
    "config_keys",
    "DEFAULT_CONFIG",
]

#: The shipped ``paper.toml`` (Table I with N = 2, R = 5e-5 I), used when no config is named.
DEFAULT_CONFIG = CONFIG_DIR / "paper.toml"


@dataclass(frozen=True)
class Config:
    """A whole run configuration."""

    robot: RobotConfig = field(default_factory=RobotConfig)
    mpc: MPCConfig = field(default_factory=MPCConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    leader: LeaderConfig = field(default_factory=LeaderConfig)
    platoon: PlatoonConfig = field(default_factory=PlatoonConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    world: WorldConfig = field(default_factory=WorldConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    run: RunConfig = field(default_factory=RunConfig)
    radio: RadioConfig = field(default_factory=RadioConfig)
    #: the learning environments' reward weights (:mod:`platoon.envs`)
    reward: RewardConfig = field(default_factory=RewardConfig)
    #: maneuvers, the ``[[events]]`` tables in time order (:mod:`platoon.problem.maneuvers`)
    events: tuple[Event, ...] = ()
    #: faults of the scenario, the ``[[faults]]`` tables in time order (:mod:`platoon.problem.faults`)
    faults: tuple[Fault, ...] = ()
    #: per-robot values, ``(robot, "section.key", value)`` sorted: the ``[robots.<name>.<section>]``
    #: tables (keys of :data:`PER_ROBOT`); :meth:`for_robot` applies them
    robots: tuple[tuple[str, str, Any], ...] = ()

    def time_budget(self) -> float:
        """The solver's time budget per step [s] (0: none), ``mpc.time_budget`` resolved."""
        budget = self.mpc.time_budget
        if budget == "auto":
            return 0.5 * self.run.deadline * self.mpc.Ts if self.run.clock == "realtime" else 0.0
        return float(budget)

    def layout(self, followers: int | None = None) -> tuple[np.ndarray, tuple[float, float]]:
        """Start poses (K+1, 3) [m, m, rad] of ``followers`` (default: the platoon's), camera field [m].

        A robot's ``[robots.<name>.start]`` pose is kept as given (:func:`check_robots` refuses
        one outside the field).
        """
        k = self.platoon.followers if followers is None else followers
        names = robot_names(k)
        given = {names.index(n): pose for n, pose in self.start_overrides().items() if n in names}
        lead = given.get(0, (self.leader.x, self.leader.y, self.leader.theta))
        field = (self.camera.field_w, self.camera.field_h)
        return start_poses(lead, self.platoon.gap, k, field, given, fixed=self.platoon.fit == "fixed")

    @property
    def sim_end(self) -> float:
        """The sim time [s] a run of this config ends at: its ticks (duration / Ts, rounded) times Ts."""
        return round(int(round(self.sim.duration / self.mpc.Ts)) * self.mpc.Ts, 9)

    def layout_shift(self) -> tuple[float, float]:
        """How far [m] the layout moved the leader from its configured pose to fit the field (x, y).

        Zero with ``platoon.fit = "fixed"`` or a given leader start; else what ``"shift"`` did.
        """
        if "leader" in self.start_overrides():
            return (0.0, 0.0)
        x, y = self.layout()[0][0, :2].tolist()
        return (round(x - self.leader.x, 9), round(y - self.leader.y, 9))

    def start_overrides(self) -> dict[str, tuple[float, float, float]]:
        """The start poses that ``[robots.<name>.start]`` tables give, by robot (unset parts 0)."""
        out: dict[str, dict[str, float]] = {}
        for robot, dotted, value in self.robots:
            if dotted.startswith("start."):
                out.setdefault(robot, {})[dotted[len("start.") :]] = value
        return {r: (v.get("x", 0.0), v.get("y", 0.0), v.get("theta", 0.0)) for r, v in out.items()}

    def for_robot(self, name: str) -> Config:
        """The config as robot ``name`` has it: its ``[robots.<name>.*]`` values over the sections.

        The measurement margin is resolved from the whole run (every robot of it) first, so an
        ``"auto"`` margin guards against the fastest robot of any pair.
        """
        own = self._own(name)
        if own is self:
            return self
        return dataclasses.replace(own, mpc=dataclasses.replace(own.mpc, margin=self.margin()))

    def listening(self) -> dict[str, tuple[str, ...]]:
        """Whom each follower hears over the radio (its ``radio.listen``, else ``platoon.topology``'s).

        Only followers that hear someone; empty: no radio in the run.  With maneuvers, whom it
        hears in any chain in force (a follower uses the plan of its predecessor of the moment).
        """
        names = robot_names(self.platoon.followers)
        given = {r: self.for_robot(r).radio.listen for r in names[1:]} if self.robots else {}
        if not self.events:
            return listening(self.platoon.topology, names, given)
        out: dict[str, tuple[str, ...]] = {}
        for _, chain in self.schedule().chains:
            for robot, heard in listening(self.platoon.topology, chain, given).items():
                out[robot] = tuple(dict.fromkeys((*out.get(robot, ()), *heard)))
        return {r: out[r] for r in names if r in out}

    def schedule(self) -> Schedule:
        """Who follows whom at every tick, and each robot's role (the ``[[events]]``' maneuvers)."""
        return Schedule(robot_names(self.platoon.followers), self.events, self.mpc.Ts)

    def links(self) -> dict[tuple[str, str], Link]:
        """Every radio link, (sender, receiver) -> its model (the receiver's ``radio`` values)."""
        out = {}
        for receiver, heard in self.listening().items():
            own = self.for_robot(receiver).radio
            link = Link(own.latency, own.loss, own.burst, own.burst_len, own.range or math.inf)
            out.update({(s, receiver): link for s in heard})
        return out

    def _own(self, name: str) -> Config:
        """The sections with ``name``'s values applied, nothing resolved."""
        vals: dict[str, dict[str, Any]] = {}
        for robot, dotted, value in self.robots:
            sec, key = dotted.split(".")
            if robot == name and sec != "start":
                vals.setdefault(sec, {})[key] = value
        cfg = self
        for sec, kv in vals.items():
            cfg = dataclasses.replace(cfg, **{sec: dataclasses.replace(getattr(cfg, sec), **kv)})
        return cfg

    def _full_speed(self) -> float:
        """The fastest any robot of the run may drive by its controller's limit [m/s]."""
        names = robot_names(self.platoon.followers)
        speeds = [self.robot.r * self.mpc.omega_max]
        speeds += [c.robot.r * c.mpc.omega_max for c in (self._own(n) for n in names if self.robots)]
        return max(speeds)

    def sensing_margin(self) -> float:
        """The margin on Eq. 13 [m] that this camera calls for (see ``measurement_margin``)."""
        cam = self.camera
        return measurement_margin(
            self.layout()[1],
            (cam.width_px, cam.height_px),
            cam.noise_pos,
            cam.latency + 1.0 / cam.fps,
            self.mpc.Ts,
            backs_at_full_speed=self.mpc.back_off == "always",
            full_speed=self._full_speed(),
        )

    def margin(self) -> float:
        """The measurement margin on Eq. 13 [m], ``mpc.margin`` resolved ("auto": :meth:`sensing_margin`)."""
        return self.sensing_margin() if self.mpc.margin == "auto" else float(self.mpc.margin)

    def mpc_params(self) -> MPCParams:
        """The controller's parameters (validated by MPCParams)."""
        m = self.mpc
        return MPCParams(
            margin=self.margin(),
            headway=self.platoon.headway if self.platoon.spacing == "time_gap" else 0.0,
            r=self.robot.r,
            l=self.robot.l,
            Ts=m.Ts,
            modes=m.modes,
            horizon=m.horizon,
            d_safe=m.d_safe,
            eps=m.eps,
            Q=m.Q,
            R=m.R,
            omega_min=m.omega_min,
            omega_max=m.omega_max,
        )

    def to_dict(self) -> dict[str, Any]:
        """Plain nested dict (tuples as lists), e.g. for recording metadata.

        Per-robot values go under ``robots`` as TOML nests them (``{"f2": {"robot": {"r": ...}}}``);
        a run with none has no ``robots`` (its bytes as before there were any).
        """
        out = _plain(dataclasses.asdict(self))
        out.pop("robots")
        out.pop("events")
        if self.events:  # none: no key, the bytes as before there were maneuvers
            out["events"] = [e.as_dict() for e in self.events]
        out.pop("faults")
        if self.faults:  # none: no key, the bytes as before there were faults
            out["faults"] = [f.as_dict() for f in self.faults]
        out["world"].pop("obstacles")
        if self.world.obstacles:  # none: no key, the bytes as before there were obstacles
            out["world"]["obstacles"] = [o.as_dict() for o in self.world.obstacles]
        nested: dict[str, dict[str, dict[str, Any]]] = {}
        for robot, dotted, value in self.robots:
            sec, key = dotted.split(".")
            nested.setdefault(robot, {}).setdefault(sec, {})[key] = _plain(value)
        if nested:
            out["robots"] = nested
        return out

    def replace(self, dotted: str, value: Any, source: str = "--set") -> Config:
        """A copy with ``section.key`` (or ``robots.<name>.section.key``) set to ``value``, checked."""
        return check_robots(_apply(self, {dotted: value}, source), source)


# Ranges checked at load time, beyond the types: (predicate, what was expected).
_RANGES: dict[str, tuple[typing.Callable[[Any], bool], str]] = {
    "robot.r": (lambda v: v > 0, "a positive number"),
    "robot.l": (lambda v: v > 0, "a positive number"),
    "robot.omega_max": (lambda v: v > 0, "a positive number"),
    "mpc.Ts": (lambda v: v > 0, "a positive number"),
    "mpc.horizon": (lambda v: 1 <= v <= 8, "an integer from 1 to 8"),
    "mpc.modes": (lambda v: v >= 3, "an integer >= 3"),
    "mpc.d_safe": (lambda v: v > 0, "a positive number"),
    "mpc.eps": (lambda v: v >= 0, "a non-negative number"),
    "mpc.margin": (
        lambda v: v == "auto" or (not isinstance(v, str) and v >= 0),
        'a number of metres >= 0 or "auto"',
    ),
    "platoon.spacing": (lambda v: v in SPACINGS, one_of(SPACINGS)),
    "platoon.headway": (lambda v: 0 <= v <= 10, "a number of seconds from 0 to 10"),
    "platoon.reference": (lambda v: v in REFERENCES, one_of(REFERENCES)),
    "platoon.fit": (lambda v: v in FITS, one_of(FITS)),
    **{
        f"reward.{k}": (lambda v: v >= 0, "a non-negative weight")
        for k in ("spacing", "domega", "safety", "collision")
    },
    "mpc.Q": (
        lambda v: all(x >= 0 for x in v) and v[0] > 0 and v[1] > 0,
        "3 non-negative numbers, the first two positive",
    ),
    "mpc.R": (lambda v: all(x >= 0 for x in v), "2 non-negative numbers"),
    "mpc.backend": (lambda v: v in BACKENDS, one_of(BACKENDS)),
    "controller.kind": (
        lambda v: bool(v.strip()) and v.count(":") <= 1,
        'a controller name (e.g. "hybrid_mpc", "pure_pursuit") or "package.module:Class"',
    ),
    "controller.kp": (lambda v: v >= 0, "a non-negative number"),
    "controller.step_timeout": (lambda v: v > 0, "a positive number of seconds"),
    "controller.ki": (lambda v: v >= 0, "a non-negative number"),
    "leader.profile": (
        lambda v: v in PROFILES or v == "waypoints" or v.count(":") == 1 or v in registered_leaders(),
        one_of((*sorted(PROFILES), "waypoints")) + ', a registered name or "package.module:function"',
    ),
    "mpc.prediction": (lambda v: v in PREDICTIONS, one_of(PREDICTIONS)),
    "mpc.time_budget": (
        lambda v: v == "auto" or (not isinstance(v, str) and v >= 0),
        'a number of seconds >= 0 (0: no limit) or "auto"',
    ),
    "mpc.back_off": (lambda v: v in BACK_OFF, one_of(BACK_OFF)),
    "mpc.avoid": (lambda v: v in AVOID, one_of(AVOID)),
    "platoon.followers": (lambda v: 1 <= v <= 64, "an integer from 1 to 64"),
    "platoon.gap": (lambda v: v > 0, "a positive number"),
    "sim.duration": (lambda v: v > 0, "a positive number"),
    "sim.seed": (lambda v: v >= 0, "a non-negative integer"),
    "world.substeps": (lambda v: 1 <= v <= 100, "an integer from 1 to 100"),
    "world.robot_radius": (lambda v: v > 0, "a positive number"),
    "world.lag": (lambda v: v >= 0, "a non-negative number"),
    "world.radius_error": (lambda v: -0.5 < v < 0.5, "a number between -0.5 and 0.5"),
    "world.slip": (lambda v: 0 <= v < 1, "a number from 0 to 1"),
    "camera.fps": (lambda v: 0 < v <= 1000, "a number in (0, 1000]"),
    "camera.width_px": (lambda v: v > 0, "a positive integer"),
    "camera.height_px": (lambda v: v > 0, "a positive integer"),
    "camera.field_w": (lambda v: v > 0, "a positive number"),
    "camera.field_h": (lambda v: v > 0, "a positive number"),
    "camera.noise_pos": (lambda v: v >= 0, "a non-negative number"),
    "camera.noise_theta": (lambda v: v >= 0, "a non-negative number"),
    "camera.latency": (lambda v: 0 <= v <= 1.0, "a number from 0 to 1"),
    "camera.drop": (lambda v: 0 <= v < 1, "a number from 0 to 1"),
    "camera.burst": (lambda v: 0 <= v < 1, "a number from 0 to 1"),
    "camera.burst_len": (lambda v: v >= 1, "an integer >= 1"),
    "camera.spike": (lambda v: 0 <= v < 1, "a number from 0 to 1"),
    "camera.spike_latency": (lambda v: 0 <= v <= 2, "a number from 0 to 2"),
    "camera.bad": (lambda v: 0 <= v < 1, "a number from 0 to 1"),
    "mpc.max_age": (lambda v: v > 0, "a positive number"),
    "mpc.own_filter": (lambda v: 0 < v <= 1, "a number in (0, 1]"),
    "mpc.lead_window": (lambda v: 0 <= v <= 1, "a number from 0 to 1"),
    "run.clock": (lambda v: v in ("lockstep", "realtime"), 'one of "lockstep", "realtime"'),
    "run.engine": (lambda v: v in ENGINES, one_of(ENGINES)),
    "run.deadline": (lambda v: 0 < v <= 1, "a number in (0, 1]"),
    "run.startup_timeout": (lambda v: v > 0, "a positive number"),
    "run.cmd_timeout": (lambda v: v > 0, "a positive number"),
    "run.watchdog_periods": (lambda v: v >= 1, "an integer >= 1"),
    "run.on_failure": (lambda v: v in ("stop", "brake", "restart"), 'one of "stop", "brake", "restart"'),
    "run.controllers_per_process": (lambda v: 0 <= v <= 64, "an integer from 0 (one process per core) to 64"),
    "run.max_restarts": (lambda v: 0 <= v <= 100, "an integer from 0 to 100"),
    "run.restart_backoff": (lambda v: 0 <= v <= 60, "a number of seconds from 0 to 60"),
    "run.stall_timeout": (lambda v: v > 0, "a positive number"),
    "run.ros2": (lambda v: -1 <= v <= 232, "a ROS domain from 0 to 232, or -1 (no bridge)"),
    "platoon.topology": (lambda v: v in TOPOLOGIES, one_of(TOPOLOGIES)),
    "radio.latency": (lambda v: 0 <= v <= 5, "a number of seconds from 0 to 5"),
    "radio.loss": (lambda v: 0 <= v < 1, "a number from 0 to 1"),
    "radio.burst": (lambda v: 0 <= v < 1, "a number from 0 to 1"),
    "radio.burst_len": (lambda v: v >= 1, "an integer >= 1"),
    "radio.range": (lambda v: v >= 0, "a number of metres >= 0 (0: no limit)"),
    "radio.max_age": (lambda v: v > 0, "a positive number of seconds"),
    "radio.leader_weight": (lambda v: 0 <= v <= 1, "a number from 0 to 1"),
    "radio.listen": (
        lambda v: all(r == "leader" or (r[:1] == "f" and r[1:].isdigit() and int(r[1:]) >= 1) for r in v),
        "a list of robots' names (leader, f1, f2, ...)",
    ),
}


def _plain(obj):
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    return obj


def _robot_key(dotted: str, source: str) -> tuple[str, str]:
    """``robots.f2.robot.r`` (or, where the key names one section, ``robots.f2.r``) -> ("f2", "robot.r")."""
    parts = dotted.split(".")
    if len(parts) not in (3, 4):
        raise ConfigError(f"{source}: unknown key {dotted!r}; per robot: robots.<robot>.<section>.<key>")
    name = parts[1]
    if name != "leader" and not (name.startswith("f") and name[1:].isdigit() and int(name[1:]) >= 1):
        raise ConfigError(f"{source}: {dotted}: {name!r} is not a robot's name (leader, f1, f2, ...)")
    if len(parts) == 3:
        hits = [k for k in PER_ROBOT if k.split(".")[1] == parts[2]]
        if len(hits) != 1:
            also = f"; say one of {', '.join(f'robots.{name}.{k}' for k in hits)}" if hits else ""
            raise ConfigError(f"{source}: unknown key {dotted!r}{also or _per_robot_keys()}")
        return name, hits[0]
    key = f"{parts[2]}.{parts[3]}"
    if key not in PER_ROBOT:
        raise ConfigError(f"{source}: {dotted}: {key} cannot be set per robot{_per_robot_keys()}")
    if name == "leader" and parts[2] in FOLLOWERS_ONLY:
        raise ConfigError(f"{source}: {dotted}: the leader has no controller (it drives its path)")
    return name, key


def _per_robot_keys() -> str:
    """``; per robot: robot.{r,l,omega_max}, ...`` (grouped by section: one line stays short)."""
    groups: dict[str, list[str]] = {}
    for key in PER_ROBOT:
        sec, name = key.split(".")
        groups.setdefault(sec, []).append(name)
    return "; per robot: " + ", ".join(f"{sec}.{{{','.join(names)}}}" for sec, names in groups.items())


_HINTS: dict[type, dict[str, Any]] = {}


def _hints(cls: type) -> dict[str, Any]:
    """``typing.get_type_hints(cls)``, once per class (not to be changed: it is shared).

    A config's keys are checked by the hundred (a summary's per-robot configs), and each call
    evaluates every annotation's string again.
    """
    hints = _HINTS.get(cls)
    if hints is None:
        hints = _HINTS[cls] = typing.get_type_hints(cls)
    return hints


def _apply_robot(cfg: Config, dotted: str, value: Any, source: str) -> tuple[str, str, Any]:
    """One per-robot value, checked as the section's own key is: ``(robot, "section.key", value)``."""
    name, key = _robot_key(dotted, source)
    sec, field_name = key.split(".")
    sec_type = StartConfig if sec == "start" else type(getattr(cfg, sec))
    v = coerce(_hints(sec_type)[field_name], value, dotted, source)
    check = _RANGES.get(key)
    if check is not None and not check[0](v):
        raise ConfigError(f"{source}: {dotted}: expected {check[1]}, got {value!r}")
    return name, key, v


def check_robots(cfg: Config, source: str) -> Config:
    """``cfg``, checked as a whole: robots and start poses; else a one-line :class:`ConfigError`.

    Every ``[robots.<name>]`` table names a robot of the run; every given start pose is inside
    the camera field.
    """
    names = robot_names(cfg.platoon.followers)
    for robot in sorted({r for r, _, _ in cfg.robots} - set(names)):
        raise ConfigError(
            f"{source}: robots.{robot}: no such robot in this run (platoon.followers = "
            f"{cfg.platoon.followers}: {', '.join(names)})"
        )
    _check_events(cfg, names, source)
    _check_faults(cfg, names, source)
    for robot, heard in cfg.listening().items():
        stray = [r for r in heard if r not in names]
        if stray:
            raise ConfigError(
                f"{source}: robots.{robot}.radio.listen: {', '.join(stray)} not a robot of this run "
                f"({', '.join(names)})"
            )
    given = cfg.start_overrides()
    if given or cfg.platoon.fit == "fixed":
        poses, size = cfg.layout()
        for robot, (x, y, th) in zip(names, poses.tolist()):
            if not (0.0 <= x <= size[0] and 0.0 <= y <= size[1]):
                what = f"robots.{robot}.start" if robot in given else f"{robot}, behind the robot ahead,"
                how = (
                    ' (platoon.fit = "fixed": the leader, its path and the obstacles stay where they are; '
                    "give fewer followers, a smaller platoon.gap, another leader pose, "
                    f'robots.{robot}.start, or platoon.fit = "shift" to move the chain in)'
                    if robot not in given
                    else ""
                )
                raise ConfigError(
                    f"{source}: {what} ({x:g}, {y:g}, {th:g}) is outside the camera field, "
                    f"{size[0]:g} x {size[1]:g} m{how}"
                )
    return cfg


def _check_faults(cfg: Config, names: list[str], source: str) -> None:
    """Each fault names a node of the run and strikes within it (a one-line ConfigError)."""
    nodes = ["world", "camera", "leader", "recorder", "viewer"]
    nodes += ["radio"] if cfg.listening() else []
    nodes += ["ros2"] if cfg.run.ros2 >= 0 else []
    nodes += [f"controller-{n}" for n in names[1:]]
    for i, f in enumerate(cfg.faults):
        if f.node not in nodes:
            raise ConfigError(
                f"{source}: faults[{i}].node: {f.node!r} is not a node of this run ({', '.join(nodes)})"
            )
        if f.at >= cfg.sim.duration:
            raise ConfigError(
                f"{source}: faults[{i}].at: {f.at:g} s is not within the run "
                f"(sim.duration = {cfg.sim.duration:g} s)"
            )


def _check_events(cfg: Config, names: list[str], source: str) -> None:
    """Each event can happen when it takes effect (the schedule says; a one-line ConfigError)."""
    if not cfg.events:
        return
    try:
        Schedule(names, cfg.events, cfg.mpc.Ts)
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None


def _apply(cfg: Config, flat: dict[str, Any], source: str) -> Config:
    sections = {f.name: f for f in dataclasses.fields(Config) if f.name not in ("robots", "events", "faults")}
    updates: dict[str, dict[str, Any]] = {}
    robots = {(r, k): v for r, k, v in cfg.robots}
    for dotted, value in flat.items():
        parts = dotted.split(".")
        if parts[0] == "robots":
            name, key, v = _apply_robot(cfg, dotted, value, source)
            robots[(name, key)] = v
            continue
        if dotted == "events":
            cfg = dataclasses.replace(cfg, events=events_from(value, source))
            continue
        if dotted == "faults":
            cfg = dataclasses.replace(cfg, faults=faults_from(value, source))
            continue
        if len(parts) != 2 or parts[0] not in sections:
            raise ConfigError(f"{source}: unknown key {dotted!r}; sections are {', '.join(sections)}")
        sec_name, key = parts
        sec_type = type(getattr(cfg, sec_name))
        hints = _hints(sec_type)
        if key not in hints:
            raise ConfigError(f"{source}: unknown key {dotted!r}; {sec_name} has {', '.join(hints)}")
        if dotted == "world.obstacles":
            updates.setdefault(sec_name, {})[key] = obstacles_from(value, dotted, source)
            continue
        v = coerce(hints[key], value, dotted, source)
        check = _RANGES.get(dotted)
        if check is not None and not check[0](v):
            raise ConfigError(f"{source}: {dotted}: expected {check[1]}, got {value!r}")
        updates.setdefault(sec_name, {})[key] = v
    for sec_name, vals in updates.items():
        cfg = dataclasses.replace(cfg, **{sec_name: dataclasses.replace(getattr(cfg, sec_name), **vals)})
    cfg = dataclasses.replace(cfg, robots=tuple((r, k, v) for (r, k), v in sorted(robots.items())))
    try:
        cfg.mpc_params()
        for name in sorted({r for r, _, _ in cfg.robots} - {"leader"}):
            try:
                cfg.for_robot(name).mpc_params()
            except ValueError as exc:
                raise ValueError(f"robots.{name}: {exc}") from None
    except ValueError as exc:
        raise ConfigError(f"{source}: {exc}") from None
    return cfg


def _flatten(data: dict[str, Any], source: str) -> dict[str, Any]:
    flat = {}
    for sec, body in data.items():
        if not isinstance(body, dict) and sec not in ("events", "faults"):
            raise ConfigError(f"{source}: {sec}: expected a [section] table, got {body!r}")
        if sec == "robots":
            flat.update(_flatten_robots(body, source))
            continue
        if sec in ("events", "faults"):  # [[events]], [[faults]]: lists of tables, checked as a whole
            flat[sec] = body
            continue
        for key, value in body.items():
            flat[f"{sec}.{key}"] = value
    return flat


def _flatten_robots(body: dict[str, Any], source: str) -> dict[str, Any]:
    """``{"f2": {"robot": {"r": 0.025}}}`` -> ``{"robots.f2.robot.r": 0.025}``."""
    flat = {}
    for robot, sections in body.items():
        if not isinstance(sections, dict):
            raise ConfigError(f"{source}: robots.{robot}: expected [robots.{robot}.<section>] tables")
        for sec, keys in sections.items():
            if not isinstance(keys, dict):
                raise ConfigError(f"{source}: robots.{robot}.{sec}: expected a [robots.{robot}.{sec}] table")
            for key, value in keys.items():
                flat[f"robots.{robot}.{sec}.{key}"] = value
    return flat


def parse_override(text: str) -> tuple[str, Any]:
    """Split ``key=value``; the value is read as a TOML value, else taken as a plain string."""
    if "=" not in text:
        raise ConfigError(f"--set: expected key=value, got {text!r}")
    key, raw = text.split("=", 1)
    key = key.strip()
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return key, value


def config_from_dict(
    data: dict[str, Any], source: str = "<config>", *, defaults: dict[str, Any] | None = None
) -> Config:
    """A :class:`Config` from nested sections as TOML reads them (``{"mpc": {"horizon": 2}}``).

    ``defaults`` (dotted keys) fill in keys the data lacks; ``source`` names the data in errors.
    """
    flat = _flatten(data, source)
    for key, value in (defaults or {}).items():
        flat.setdefault(key, value)
    return check_robots(_apply(Config(), flat, source), source)


def config_hash(cfg: Config) -> str:
    """The sha256 of the resolved config's canonical JSON: what a run's nodes and a sweep compare.

    ``run.engine`` is left out: both engines run the same run (a sweep's row is one run's, on
    either); so is ``run.ros2``: the bridge only listens.
    """
    plain = cfg.to_dict()
    plain["run"].pop("engine", None)
    plain["run"].pop("ros2", None)
    return hashlib.sha256(json.dumps(plain, sort_keys=True).encode()).hexdigest()


def config_differences(mine: dict[str, Any], theirs: dict[str, Any]) -> list[tuple[str, Any, Any]]:
    """``(dotted key, mine, theirs)`` for every key whose values differ (absent: None), sorted."""
    a, b = _flatten(mine, "<mine>"), _flatten(theirs, "<theirs>")
    return [(k, a.get(k), b.get(k)) for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]


def apply_overrides(cfg: Config, overrides: list[str] | None) -> Config:
    """``cfg`` with each ``key=value`` of ``overrides`` applied in turn (as ``--set`` does)."""
    return check_robots(_overrides(cfg, overrides), "--set")


def _overrides(cfg: Config, overrides: list[str] | None) -> Config:
    for item in overrides or []:
        key, value = parse_override(item)
        cfg = _apply(cfg, {key: value}, f"--set {item}")
    return cfg


def load_config(path: str | Path | None = None, overrides: list[str] | None = None) -> Config:
    """Load a TOML config and apply ``key=value`` overrides.

    ``path`` is a file, or the name of a shipped config (``paper``, ``long_chain``, ...); None
    is the shipped ``paper.toml``.  A sweep spec (a ``[sweep]`` table) is not a run config.
    A ``.json`` file is a resolved config, every key given (:meth:`Config.to_dict`, as a run
    writes the config it was handed in code): read as it is, as a recorded one is.
    """
    path = resolve_config(path)
    if path.suffix == ".json":
        return _resolved(path, overrides)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read config: {exc.strerror or exc}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    if "sweep" in data:
        raise ConfigError(f"{path}: a sweep spec, not a run config")
    # Robots are checked against the platoon once the overrides are in (one may add followers).
    flat = _flatten(data, str(path))
    cfg = _apply(Config(), flat, str(path))
    source = f"{path} with --set" if overrides else str(path)
    over = {parse_override(o)[0] for o in overrides or []}
    given = set(flat) | over
    # The shipped files' leader poses are ours (Table I's start), a user's file's or --set's theirs.
    mine = over | (set() if path.parent.resolve() == CONFIG_DIR.resolve() else set(flat))
    cfg = _fit(_overrides(cfg, overrides), given, mine)
    cfg = _policy_paths(
        cfg, path.parent if path.parent.resolve() != CONFIG_DIR.resolve() else None, set(flat)
    )
    return wheel_limits(check_robots(cfg, source), given, source)


def _policy_paths(cfg: Config, folder: Path | None, in_file: set[str]) -> Config:
    """Policy files (``controller.policy``) as absolute paths: the recording holds where they were.

    From the config file's folder if it gave them, else from the working folder (``--set``).
    """

    def where(value: str, key: str) -> str:
        if not value or Path(value).is_absolute():
            return value
        base = folder if folder is not None and key in in_file else Path.cwd()
        return str((base / value).resolve())

    ctrl = cfg.controller
    cfg = dataclasses.replace(
        cfg, controller=dataclasses.replace(ctrl, policy=where(ctrl.policy, "controller.policy"))
    )
    robots = tuple(
        (r, k, where(v, f"robots.{r}.{k}") if k == "controller.policy" else v) for r, k, v in cfg.robots
    )
    return dataclasses.replace(cfg, robots=robots)


def _fit(cfg: Config, given: set[str], users: set[str]) -> Config:
    """``platoon.fit`` unset: "fixed" when the config places what the layout must not move.

    A user's leader pose (``leader.x``/``leader.y`` in their file or ``--set``), a
    ``"waypoints"`` path and ``world.obstacles`` are world coordinates: shifting the chain would
    move it away from them.  Resolved as a config is loaded, so the recording holds the answer
    (a recording without the key: "shift", as it ran).
    """
    if "platoon.fit" in given:
        return cfg
    placed = (
        bool({"leader.x", "leader.y"} & users)
        or bool(cfg.world.obstacles)
        or cfg.leader.profile == "waypoints"
    )
    return dataclasses.replace(cfg, platoon=dataclasses.replace(cfg.platoon, fit="fixed")) if placed else cfg


def _resolved(path: Path, overrides: list[str] | None) -> Config:
    """A resolved config from a JSON file (:func:`config_from_dict`), then ``overrides``."""
    try:
        data = json.loads(path.read_text())
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read config: {exc.strerror or exc}") from None
    except ValueError as exc:
        raise ConfigError(f"{path}: not valid JSON: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: not a config: a JSON object of sections expected")
    return apply_overrides(config_from_dict(data, str(path)), overrides)


def wheel_limits(cfg: Config, given: set[str], source: str) -> Config:
    """Each controller's wheel limits within its robot's: unset ones follow ``robot.omega_max``.

    ``mpc.omega_min``/``omega_max`` not given default to ∓ ``robot.omega_max``; a robot's own
    ``[robots.<name>.robot] omega_max`` tightens the limits it inherits unless its own
    ``[robots.<name>.mpc]`` gives them.  A limit given looser than its robot's wheels is refused
    (the world would clip what the controller plans).  Applied as a config is loaded, not to a
    recorded one: a recording replays with the limits it recorded.
    """
    w = cfg.robot.omega_max
    hi = cfg.mpc.omega_max if "mpc.omega_max" in given else w
    lo = cfg.mpc.omega_min if "mpc.omega_min" in given else -w
    cfg = dataclasses.replace(cfg, mpc=dataclasses.replace(cfg.mpc, omega_max=hi, omega_min=lo))
    _looser(cfg.mpc.omega_min, cfg.mpc.omega_max, w, "mpc", "robot.omega_max", source)
    robots = {(r, k): v for r, k, v in cfg.robots}
    for n in robot_names(cfg.platoon.followers):
        own = cfg._own(n)
        wn = own.robot.omega_max
        if (n, "mpc.omega_max") not in robots and own.mpc.omega_max > wn:
            robots[(n, "mpc.omega_max")] = wn
        if (n, "mpc.omega_min") not in robots and own.mpc.omega_min < -wn:
            robots[(n, "mpc.omega_min")] = -wn
        lo, hi = (
            robots.get((n, "mpc.omega_min"), own.mpc.omega_min),
            robots.get((n, "mpc.omega_max"), own.mpc.omega_max),
        )
        _looser(lo, hi, wn, f"robots.{n}.mpc", f"{n}'s robot.omega_max", source)
    return dataclasses.replace(cfg, robots=tuple((r, k, v) for (r, k), v in sorted(robots.items())))


def _looser(lo: float, hi: float, wheels: float, where: str, what: str, source: str) -> None:
    if hi > wheels + 1e-12:
        raise ConfigError(
            f"{source}: {where}.omega_max: {hi:g} is looser than {what} = {wheels:g} (give at most it)"
        )
    if lo < -wheels - 1e-12:
        raise ConfigError(
            f"{source}: {where}.omega_min: {lo:g} is looser than -{what} = {-wheels:g} (give at least it)"
        )


def config_keys() -> list[dict[str, str]]:
    """Every config key as ``platoon configs --keys`` lists it: key, type, default, unit, range.

    Units from :data:`platoon.problem.sections.UNITS`, ranges from the checks :func:`load_config`
    makes (their one-line messages), per robot from :data:`PER_ROBOT`.
    """
    out = []
    for sec in (f for f in dataclasses.fields(Config) if f.name not in ("robots", "events", "faults")):
        cls = _hints(Config)[sec.name]
        hints = _hints(cls)
        for f in dataclasses.fields(cls):
            key = f"{sec.name}.{f.name}"
            default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc,operator]
            out.append({
                "key": key,
                "type": _type_name(hints[f.name]),
                "default": json.dumps(_plain(default)) if not isinstance(default, str) else repr(default),
                "unit": UNITS.get(key, ""),
                "range": _RANGES[key][1] if key in _RANGES else "",
                "per_robot": "yes" if key in PER_ROBOT else "",
            })  # fmt: skip
    return out


def _type_name(hint: Any) -> str:
    return getattr(hint, "__name__", None) or str(hint).replace("typing.", "")
