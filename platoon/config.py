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
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from platoon.errors import ConfigError
from platoon.problem.layout import measurement_margin, start_poses
from platoon.problem.leader import PROFILES, registered_leaders
from platoon.problem.obstacles import Obstacle, obstacles_from
from platoon.problem.params import BACK_OFF, BACKENDS, PREDICTIONS, REFERENCES, SPACINGS, MPCParams, one_of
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
    "DEFAULT_CONFIG",
]

#: The shipped ``paper.toml`` (Table I with N = 2, R = 5e-5 I), used when no config is named.
DEFAULT_CONFIG = CONFIG_DIR / "paper.toml"


@dataclass(frozen=True)
class RobotConfig:
    """Robot geometry and its wheels' physical limit.

    r: wheel radius [m]; l: wheel track [m]; omega_max: the fastest either wheel turns, either
    way [rad/s] (the world clips every command beyond it; default the limit of Table I).
    """

    r: float = MPCParams.r
    l: float = MPCParams.l
    omega_max: float = MPCParams.omega_max


@dataclass(frozen=True)
class MPCConfig:
    """Controller settings (Table I); see :class:`platoon.control.mpc.MPCParams` for units.

    The defaults are MPCParams's own, so Table I is written down once.
    """

    Ts: float = MPCParams.Ts
    horizon: int = MPCParams.horizon
    modes: int = MPCParams.modes
    d_safe: float = MPCParams.d_safe
    eps: float = MPCParams.eps
    #: measurement margin on Eq. 13 [m] (>= 0), or "auto": derived from the camera (pixel size
    #: over the field, noise, frame age) and the back-off rule, for both robots of a pair
    #: (:meth:`Config.sensing_margin`); 0 is the paper's loop
    margin: float | str = MPCParams.margin
    Q: tuple[float, float, float] = MPCParams.Q
    R: tuple[float, float] = MPCParams.R
    omega_min: float = MPCParams.omega_min
    omega_max: float = MPCParams.omega_max
    backend: str = "enumeration"
    #: leader prediction: "hold" (last observed position) or "constant_velocity"
    prediction: str = "hold"
    #: roll the own observed pose forward over the camera latency by the commands sent
    delay_compensation: bool = True
    #: brake when the newest good frame of itself or its predecessor is older than this [s]
    max_age: float = 0.5
    #: the predecessor's position is the mean of its frames within this span of the newest [s]
    lead_window: float = 0.1
    #: own-pose observer gain in (0, 1]: the share of each new frame (1: frames as they are)
    own_filter: float = 0.3
    #: "minimal": drive backwards only when Eq. 13 demands it, and only as fast as it demands;
    #: "safety": only when Eq. 13 demands it, then as the optimum says; "always": the optimum
    back_off: str = "minimal"
    #: seconds a step's solver may take, after which it answers with the best found so far
    #: (``Solution.status = "time_limit"``); 0: no limit; "auto": none in lockstep (exact and
    #: deterministic), half the command deadline in realtime (0.5 * run.deadline * Ts)
    time_budget: float | str = "auto"


@dataclass(frozen=True)
class ControllerConfig:
    """Which controller drives the followers (docs: README, "Bring your own controller").

    kind: "hybrid_mpc" (the paper's, configured by ``[mpc]``), "pure_pursuit" (the baseline),
    a name registered in the entry-point group ``platoon.controllers``, or "package.module:Class".
    kp [1/s], ki [1/s^2]: the pure-pursuit baseline's PI gains on the spacing error.
    """

    kind: str = "hybrid_mpc"
    kp: float = 1.0
    ki: float = 0.2


@dataclass(frozen=True)
class LeaderConfig:
    """The leader: its scripted path and its initial pose [m, m, rad].

    profile: a shipped profile (``paper``, ``curve``, ``stop_and_go``, ``emergency_stop``,
    ``figure_eight``, ``lane_change``), ``"waypoints"`` (drive through ``waypoints``, rows
    [t, x, y] of [s, m, m], or the rows of the CSV file ``path`` with columns t, x, y), a name
    registered in the entry-point group ``platoon.leaders``, or ``"package.module:function"``
    (see :mod:`platoon.control.leaders`).
    """

    profile: str = "paper"
    x: float = 0.45
    y: float = 0.30
    theta: float = 0.4
    waypoints: tuple[tuple[float, float, float], ...] = ()
    path: str = ""


@dataclass(frozen=True)
class PlatoonConfig:
    """followers: K; gap: initial spacing between consecutive robots [m]; the spacing policy.

    ``spacing = "constant"`` is the paper's (desired distance d_safe + margin + eps);
    ``"time_gap"`` adds ``headway`` [s] times the follower's own speed (constant time headway).
    """

    followers: int = 1
    gap: float = 0.2
    spacing: str = "constant"
    headway: float = 0.0
    #: the follower's reference: "direct" (the paper's: d_des straight behind the predecessor's
    #: current position) or "trail" (d_des of arc behind it along the path it was seen to drive,
    #: with that path's heading; "direct" while the trail is shorter), docs/design.md
    reference: str = "direct"


@dataclass(frozen=True)
class SimConfig:
    """duration: sim time [s]; seed: random seed for every noise source."""

    duration: float = 18.0
    seed: int = 0


@dataclass(frozen=True)
class WorldConfig:
    """The pymunk world.

    substeps: physics steps per control period; robot_radius [m] for collisions; lag: time
    constant of a first-order wheel-speed lag [s] (0: none); radius_error: relative error of
    the true wheel radius against the controller's r; slip: fraction of wheel speed lost.
    """

    substeps: int = 4
    robot_radius: float = 0.035
    #: static obstacles, ``[[world.obstacles]]`` tables: circles (x, y, radius) and boxes (x, y
    #: the centre, w, h along the box's own axes, theta) [m, rad]; collisions with them count
    #: as with robots, and every controller knows them (:mod:`platoon.problem.obstacles`)
    obstacles: tuple[Obstacle, ...] = ()
    lag: float = 0.0
    radius_error: float = 0.0
    slip: float = 0.0


@dataclass(frozen=True)
class CameraConfig:
    """The overhead camera.

    Frame rate [Hz], resolution [px] over the field [m], noise (sigma, [m] and [rad]), latency
    [s] from capture to delivery, frame-drop probability, and the faults below.
    """

    fps: float = 30.0
    width_px: int = 640
    height_px: int = 480
    field_w: float = 1.6
    field_h: float = 1.2
    noise_pos: float = 0.001
    noise_theta: float = 0.01
    latency: float = 0.05
    drop: float = 0.0
    #: faults: probability that a burst of ``burst_len`` lost frames starts at a frame
    burst: float = 0.0
    burst_len: int = 10
    #: probability of a latency spike, and its extra delay [s]
    spike: float = 0.0
    spike_latency: float = 0.2
    #: probability of a broken pose (NaN or outside the field)
    bad: float = 0.0


@dataclass(frozen=True)
class RunConfig:
    """How a multi-process run is paced.

    clock: "lockstep" (the world waits for every command) or "realtime" (wall-clock pacing);
    deadline: in realtime, the part of Ts a command may take before it counts as missed;
    startup_timeout: wall seconds to wait for every node to come up.
    """

    clock: str = "lockstep"
    deadline: float = 0.5
    startup_timeout: float = 30.0
    #: lockstep: wall seconds the world waits for a tick's commands before the run fails
    #: (on_failure "restart" or "brake": startup_timeout, and the launcher decides)
    cmd_timeout: float = 1.0
    #: realtime: a robot whose newest command is this many control periods old is braked
    watchdog_periods: int = 3
    #: what the launcher does when a node dies: "stop" (brake all, end the run, exit 1),
    #: "brake" (that robot stands and the world stops waiting for it; the run goes on to its
    #: end and exits 1 naming the node), "restart" (start a controller, a controller group,
    #: the leader or the viewer again; it rejoins at the next tick)
    on_failure: str = "stop"
    #: restarts allowed per node process; one that needs more fails the run as "stop" would
    max_restarts: int = 3
    #: wall seconds before the first restart of a node, doubling with each further restart
    restart_backoff: float = 0.5
    #: wall seconds without a tick after which the run fails, naming the nodes it waits for
    stall_timeout: float = 10.0
    #: followers' controllers per OS process (each keeps its own Zenoh session and keys);
    #: 0: as many as give one controller process per CPU core (the default: on two cores it
    #: saves most of the start-up and a wake-up per follower per tick, docs/benchmarks.md)
    controllers_per_process: int = 0
    #: authenticate every node (a random credential each, per run) and let each put only its
    #: own keys (Zenoh's usrpwd authentication and access control, at the router)
    secure: bool = True
    #: start the run's nodes by forking them from one process that imported their code once
    #: (``agents.zygote``); false: each is a fresh ``python -m agents`` (same code, same bits)
    fork_server: bool = True


@dataclass(frozen=True)
class StartConfig:
    """One robot's start pose, only in its ``[robots.<name>.start]`` table: x, y [m], theta [rad].

    Unset, the leader starts at ``leader.x, .y, .theta`` and each follower ``platoon.gap``
    behind the robot ahead (:meth:`Config.layout`).
    """

    x: float = 0.0
    y: float = 0.0
    theta: float = 0.0


#: The keys a ``[robots.<name>.<section>]`` table may set: what one robot may have of its own
#: (its wheels, size, limits, slip, its controller and MPC tuning, its start pose).
PER_ROBOT: tuple[str, ...] = (
    "robot.r",
    "robot.l",
    "robot.omega_max",
    "world.robot_radius",
    "world.radius_error",
    "world.slip",
    "mpc.horizon",
    "mpc.Q",
    "mpc.R",
    "mpc.omega_min",
    "mpc.omega_max",
    "controller.kind",
    "controller.kp",
    "controller.ki",
    "start.x",
    "start.y",
    "start.theta",
)

#: Per-robot sections the leader has none of (it drives its path, with no controller).
_FOLLOWERS_ONLY = ("mpc", "controller")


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
        names = ["leader"] + [f"f{i}" for i in range(1, k + 1)]
        given = {names.index(n): pose for n, pose in self.start_overrides().items() if n in names}
        lead = given.get(0, (self.leader.x, self.leader.y, self.leader.theta))
        return start_poses(lead, self.platoon.gap, k, (self.camera.field_w, self.camera.field_h), given)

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
        names = ["leader"] + [f"f{i}" for i in range(1, self.platoon.followers + 1)]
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
    "run.deadline": (lambda v: 0 < v <= 1, "a number in (0, 1]"),
    "run.startup_timeout": (lambda v: v > 0, "a positive number"),
    "run.cmd_timeout": (lambda v: v > 0, "a positive number"),
    "run.watchdog_periods": (lambda v: v >= 1, "an integer >= 1"),
    "run.on_failure": (lambda v: v in ("stop", "brake", "restart"), 'one of "stop", "brake", "restart"'),
    "run.controllers_per_process": (lambda v: 0 <= v <= 64, "an integer from 0 (one process per core) to 64"),
    "run.max_restarts": (lambda v: 0 <= v <= 100, "an integer from 0 to 100"),
    "run.restart_backoff": (lambda v: 0 <= v <= 60, "a number of seconds from 0 to 60"),
    "run.stall_timeout": (lambda v: v > 0, "a positive number"),
}


def _plain(obj):
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    return obj


def _describe(tp) -> str:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(a) for a in typing.get_args(tp))
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {_describe(args[0]).removeprefix('a ')}s"
        return f"a list of {len(args)} numbers"
    return {float: "a number", int: "an integer", str: "a string", bool: "true or false"}.get(tp, str(tp))


def _coerce(tp, value, key: str, source: str):
    """Check ``value`` against type ``tp``; returns it converted (ints accepted as floats)."""
    bad = ConfigError(f"{source}: {key}: expected {_describe(tp)}, got {value!r}")
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        for arg in typing.get_args(tp):
            try:
                return _coerce(arg, value, key, source)
            except ConfigError:
                continue
        raise bad
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:  # any length, each of one type
            if not isinstance(value, (list, tuple)):
                raise bad
            return tuple(_coerce(args[0], v, key, source) for v in value)
        if not isinstance(value, (list, tuple)) or len(value) != len(args):
            raise bad
        return tuple(_coerce(a, v, key, source) for a, v in zip(args, value))
    if tp is bool:
        if not isinstance(value, bool):
            raise bad
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise bad
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise bad
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise bad
        return value
    raise bad  # pragma: no cover - no other field types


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
    if name == "leader" and parts[2] in _FOLLOWERS_ONLY:
        raise ConfigError(f"{source}: {dotted}: the leader has no controller (it drives its path)")
    return name, key


def _per_robot_keys() -> str:
    return f"; per robot: {', '.join(PER_ROBOT)}"


def _apply_robot(cfg: Config, dotted: str, value: Any, source: str) -> tuple[str, str, Any]:
    """One per-robot value, checked as the section's own key is: ``(robot, "section.key", value)``."""
    name, key = _robot_key(dotted, source)
    sec, field_name = key.split(".")
    sec_type = StartConfig if sec == "start" else type(getattr(cfg, sec))
    v = _coerce(typing.get_type_hints(sec_type)[field_name], value, dotted, source)
    check = _RANGES.get(key)
    if check is not None and not check[0](v):
        raise ConfigError(f"{source}: {dotted}: expected {check[1]}, got {value!r}")
    return name, key, v


def check_robots(cfg: Config, source: str) -> Config:
    """``cfg``, checked as a whole: robots and start poses; else a one-line :class:`ConfigError`.

    Every ``[robots.<name>]`` table names a robot of the run; every given start pose is inside
    the camera field.
    """
    names = ["leader"] + [f"f{i}" for i in range(1, cfg.platoon.followers + 1)]
    for robot in sorted({r for r, _, _ in cfg.robots} - set(names)):
        raise ConfigError(
            f"{source}: robots.{robot}: no such robot in this run (platoon.followers = "
            f"{cfg.platoon.followers}: {', '.join(names)})"
        )
    given = cfg.start_overrides()
    if given:
        poses, size = cfg.layout()
        for robot, (x, y, th) in zip(names, poses.tolist()):
            if not (0.0 <= x <= size[0] and 0.0 <= y <= size[1]):
                what = f"robots.{robot}.start" if robot in given else f"{robot}, behind the robot ahead,"
                raise ConfigError(
                    f"{source}: {what} ({x:g}, {y:g}, {th:g}) is outside the camera field, "
                    f"{size[0]:g} x {size[1]:g} m"
                )
    return cfg


def _apply(cfg: Config, flat: dict[str, Any], source: str) -> Config:
    sections = {f.name: f for f in dataclasses.fields(Config) if f.name != "robots"}
    updates: dict[str, dict[str, Any]] = {}
    robots = {(r, k): v for r, k, v in cfg.robots}
    for dotted, value in flat.items():
        parts = dotted.split(".")
        if parts[0] == "robots":
            name, key, v = _apply_robot(cfg, dotted, value, source)
            robots[(name, key)] = v
            continue
        if len(parts) != 2 or parts[0] not in sections:
            raise ConfigError(f"{source}: unknown key {dotted!r}; sections are {', '.join(sections)}")
        sec_name, key = parts
        sec_type = type(getattr(cfg, sec_name))
        hints = typing.get_type_hints(sec_type)
        if key not in hints:
            raise ConfigError(f"{source}: unknown key {dotted!r}; {sec_name} has {', '.join(hints)}")
        if dotted == "world.obstacles":
            updates.setdefault(sec_name, {})[key] = obstacles_from(value, dotted, source)
            continue
        v = _coerce(hints[key], value, dotted, source)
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
        if not isinstance(body, dict):
            raise ConfigError(f"{source}: {sec}: expected a [section] table, got {body!r}")
        if sec == "robots":
            flat.update(_flatten_robots(body, source))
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
    """The sha256 of the resolved config's canonical JSON: what a run's nodes and a sweep compare."""
    return hashlib.sha256(json.dumps(cfg.to_dict(), sort_keys=True).encode()).hexdigest()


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
    """
    path = resolve_config(path)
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
    cfg = _apply(Config(), _flatten(data, str(path)), str(path))
    return check_robots(_overrides(cfg, overrides), f"{path} with --set" if overrides else str(path))
