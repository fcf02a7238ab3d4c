"""The sections of a run's configuration: typed, frozen, with units and defaults (Table I).

Plain dataclasses, one per ``[section]`` of a TOML config; :mod:`platoon.config` loads and
checks them (every key's type and range) and holds them together in its ``Config``.
"""

from __future__ import annotations

import math
import types
import typing
from dataclasses import dataclass

from platoon.errors import ConfigError
from platoon.problem.obstacles import Obstacle
from platoon.problem.params import MPCParams

__all__ = [
    "ENGINES",
    "RobotConfig",
    "MPCConfig",
    "ControllerConfig",
    "LeaderConfig",
    "PlatoonConfig",
    "SimConfig",
    "WorldConfig",
    "CameraConfig",
    "RunConfig",
    "RadioConfig",
    "StartConfig",
    "PER_ROBOT",
    "FOLLOWERS_ONLY",
    "coerce",
    "describe",
]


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
    #: Eq. 13 against "predecessor" (the paper's) or "all": every other robot (held where last
    #: seen) and every obstacle within the horizon's reach, a row each per step (docs/design.md)
    avoid: str = "predecessor"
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
    step_timeout [s]: wall seconds a ``decide`` may take; one that takes longer fails its
    follower's node, naming the robot and the tick (:mod:`platoon.control.checks`).
    """

    kind: str = "hybrid_mpc"
    kp: float = 1.0
    ki: float = 0.2
    step_timeout: float = 10.0
    #: kind "policy": the trained policy's file (a NumPy .npz, :mod:`platoon.control.policy`); a
    #: relative path is taken from the config file's folder (the working folder for --set)
    policy: str = ""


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
    #: who hears whom over the radio (issue 27): "camera" (the paper's: no radio),
    #: "predecessor" (each follower its predecessor's plan), "predecessor_leader" (and the
    #: leader's); a follower's own ``[robots.<name>.radio] listen`` list comes first
    topology: str = "camera"
    #: how the start line fits the camera field: "shift" (the chain, leader too, moved in and
    #: the field grown to fit: the paper's default pose) or "fixed" (the leader's pose, its
    #: waypoints and the obstacles are world coordinates, never moved: the field grows up and
    #: right, a robot left outside it is refused).  Unset: "fixed" when the config places any
    #: of them (leader.x/y, "waypoints", world.obstacles), else "shift"
    fit: str = "shift"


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


#: The engines a run can have (``run.engine``).
#: How the start line fits the camera field (``platoon.fit``).
FITS = ("shift", "fixed")
ENGINES = ("processes", "local")


@dataclass(frozen=True)
class RunConfig:
    """How a multi-process run is paced.

    clock: "lockstep" (the world waits for every command) or "realtime" (wall-clock pacing);
    deadline: in realtime, the part of Ts a command may take before it counts as missed;
    startup_timeout: wall seconds to wait for every node to come up.
    """

    clock: str = "lockstep"
    #: how the run's nodes run (README, "Two engines"): "processes" (an OS process each, over
    #: Zenoh) or "local" (every node in one process, the same bytes; lockstep only)
    engine: str = "processes"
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
    #: a run in which robots collided (the world's collision events) exits 1 instead of 0
    fail_on_collision: bool = False
    #: the ROS 2 bridge (``platoon run --ros2 DOMAIN``): the ROS domain it publishes the run in,
    #: as rmw_zenoh does (README, "ROS 2"); -1: no bridge
    ros2: int = -1


@dataclass(frozen=True)
class RewardConfig:
    """The learning environments' reward per step (:mod:`platoon.envs`), each term's weight (>= 0).

    reward = - spacing * e^2 - domega * |delta omega|^2 - safety * [gap < d_safe + margin]
    - collision * [a collision], with e the ground-truth gap to the predecessor minus the run's
    d_des (d_safe + margin + eps + h * v, v the true speed) [m] and delta omega the change of the
    wheel speeds from the last step [rad/s].
    """

    spacing: float = 100.0
    domega: float = 0.01
    safety: float = 1.0
    collision: float = 100.0


@dataclass(frozen=True)
class RadioConfig:
    """The radio emulator's links (issue 27, :mod:`platoon.problem.radio`): every link the same.

    latency [s] from sending to delivery (at least one control period in lockstep); loss:
    probability that a plan is lost; burst, burst_len: probability that a burst of
    ``burst_len`` lost plans starts at a plan; range [m] beyond which nothing arrives (0: no
    limit); max_age [s]: a plan older than this is not used (the follower falls back to
    ``mpc.prediction``); listen: per robot only, the robots whose plans it hears (empty: the
    topology's).
    """

    latency: float = 0.0
    loss: float = 0.0
    burst: float = 0.0
    burst_len: int = 10
    range: float = 0.0
    max_age: float = 0.3
    #: predecessor_leader: how far a follower's prediction of its predecessor moves from the
    #: predecessor's plan towards where the leader's plan says it should be (0: not at all)
    leader_weight: float = 0.5
    listen: tuple[str, ...] = ()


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
    "controller.policy",
    "controller.kp",
    "controller.ki",
    "radio.listen",
    "radio.latency",
    "radio.loss",
    "radio.range",
    "start.x",
    "start.y",
    "start.theta",
)

#: The unit of each config key that has one (``platoon configs --keys``); "Ts": in control periods.
UNITS: dict[str, str] = {
    "robot.r": "m", "robot.l": "m", "robot.omega_max": "rad/s",
    "mpc.Ts": "s", "mpc.d_safe": "m", "mpc.eps": "m", "mpc.margin": "m",
    "mpc.Q": "1/m², 1/m², 1/rad²", "mpc.R": "s²/rad²", "mpc.omega_min": "rad/s", "mpc.omega_max": "rad/s",
    "mpc.max_age": "s", "mpc.lead_window": "s", "mpc.time_budget": "s",
    "controller.kp": "1/s", "controller.ki": "1/s²", "controller.step_timeout": "s (wall)",
    "leader.x": "m", "leader.y": "m", "leader.theta": "rad", "leader.waypoints": "[s, m, m] rows",
    "platoon.gap": "m", "platoon.headway": "s", "sim.duration": "s",
    "world.robot_radius": "m", "world.obstacles": "m, rad", "world.lag": "s",
    "camera.fps": "1/s", "camera.width_px": "px", "camera.height_px": "px", "camera.field_w": "m",
    "camera.field_h": "m", "camera.noise_pos": "m", "camera.noise_theta": "rad", "camera.latency": "s",
    "camera.spike_latency": "s",
    "run.deadline": "Ts", "run.startup_timeout": "s (wall)", "run.cmd_timeout": "s (wall)",
    "run.watchdog_periods": "Ts", "run.restart_backoff": "s (wall)", "run.stall_timeout": "s (wall)",
    "radio.latency": "s", "radio.range": "m", "radio.max_age": "s",
}  # fmt: skip

#: Per-robot sections the leader has none of (it drives its path, with no controller).
FOLLOWERS_ONLY = ("mpc", "controller")


def describe(tp) -> str:
    """What a value of type ``tp`` must be, as an error message says it (``a list of 3 numbers``)."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(describe(a) for a in typing.get_args(tp))
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {describe(args[0]).removeprefix('a ')}s"
        return f"a list of {len(args)} numbers"
    return {float: "a number", int: "an integer", str: "a string", bool: "true or false"}.get(tp, str(tp))


def coerce(tp, value, key: str, source: str):
    """Check ``value`` against type ``tp``; returns it converted (ints accepted as floats)."""
    bad = ConfigError(f"{source}: {key}: expected {describe(tp)}, got {value!r}")
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        for arg in typing.get_args(tp):
            try:
                return coerce(arg, value, key, source)
            except ConfigError:
                continue
        raise bad
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:  # any length, each of one type
            if not isinstance(value, (list, tuple)):
                raise bad
            return tuple(coerce(args[0], v, key, source) for v in value)
        if not isinstance(value, (list, tuple)) or len(value) != len(args):
            raise bad
        return tuple(coerce(a, v, key, source) for a, v in zip(args, value))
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
