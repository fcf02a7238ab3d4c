"""A run's node graph, declared once: every node, the keys it puts, serves and takes, and its role.

Built from the config alone (:func:`run_graph`), it is what everything else derives from: the
router's access rules (:func:`platoon.io.auth.access_control`), the processes engine's plan of
processes (:meth:`RunGraph.units`), the nodes the world waits for before its first tick
(:meth:`RunGraph.needed`), the supervisor's policy (:attr:`NodeSpec.spare`), the recorder's
provenance, the SDK's nodes and the one-process engine, whose bus refuses a put outside the
putting node's declared keys.  Nothing else lists nodes or keys.

=============  =========================================================================  =====
node           puts (besides ``node/<name>``)                                             spare
=============  =========================================================================  =====
world          ``world/poses``, ``world/events``, ``world/done``, ``clock``,              no
               ``camera/ready`` (the final tick), ``timing/world``, ``topology``
camera         ``camera/poses``, ``camera/ready``                                         no
radio          ``radio/ready``                                                            yes
leader         ``cmd/leader``, ``radio/plan/leader``                                      yes
controller-fK  ``cmd/fK``, ``mpc/fK/diagnostics``, ``radio/plan/fK``                      yes
recorder       (nothing)                                                                  no
viewer         ``viewer``                                                                 yes
ros2           its ROS topics' keys (``<domain>/...``, ``run.ros2``) and ROS tokens       yes
=============  =========================================================================  =====

A key appears only in a run that uses it (``topology`` with ``[[events]]``, a plan key for a robot
someone hears, the radio with a radio).  The launcher is not a node but puts too: ``control/stop``,
``control/brake``, a ``gone`` ``radio/ready``, and the world's end in its place (:attr:`RunGraph.launcher`).
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from dataclasses import dataclass

from platoon.config import Config
from platoon.errors import ConfigError
from platoon.io.messages import MAX_PAYLOAD, Keys, encode
from platoon.io.transport import key_matches
from platoon.problem.chain import robot_names
from platoon.problem.radio import senders

__all__ = ["NodeSpec", "RosAccess", "RunGraph", "Unit", "auto_grouping", "check_sizes", "cores"]
__all__ += ["ready_size", "run_graph"]


@dataclass(frozen=True)
class NodeSpec:
    """One node of a run.

    Attributes
    ----------
    name : str
        Its name: liveliness token ``alive/<name>``, credential, log file (``controller-f2``).
    kind : str
        What runs it: ``world``, ``camera``, ``radio``, ``leader``, ``controller``, ``recorder``,
        ``viewer`` (``python -m agents KIND``).
    robots : tuple of str
        The robots whose commands it sends (the leader's, a follower's; none for the rest).
    puts, serves, takes : tuple of str
        Key expressions it may put on, answers queries on, and subscribes to.
    spare : bool
        Whether the run can restart it or go on without it (``run.on_failure``); the rest stop
        the run whatever the policy.
    needed : bool
        Whether the world waits for its liveliness token before the first tick.
    """

    name: str
    kind: str
    robots: tuple[str, ...] = ()
    puts: tuple[str, ...] = ()
    serves: tuple[str, ...] = ()
    takes: tuple[str, ...] = ()
    spare: bool = False
    needed: bool = True
    #: liveliness tokens it may declare beyond its ``alive/<name>`` (the bridge's ROS ones)
    tokens: tuple[str, ...] = ()

    def may_put(self, key: str) -> bool:
        """Whether ``key`` is one of this node's (its declared puts, or its ``node/<name>``)."""
        return any(key_matches(p, key) for p in self.puts)

    def may_take(self, expr: str) -> bool:
        """Whether the subscription ``expr`` is one this node declared."""
        return expr in self.takes


@dataclass(frozen=True)
class RosAccess:
    """What the ROS side of a run may do (``run.ros2``): the bridge's domain, the clients' rights.

    ROS clients (RViz2, ``ros2 topic echo``, a ROS controller) share one credential
    (:attr:`client`): they may read the domain's keys and tokens, declare their own tokens, and
    put only :attr:`commands` (``/<robot>/cmd_vel`` of the robots driven from ROS).
    """

    domain: int
    topics: dict[str, str]
    commands: tuple[str, ...] = ()
    #: the followers whose controller node takes its commands from ROS (``controller.kind = "ros2"``)
    driven: tuple[str, ...] = ()
    client: str = "ros2-client"

    @property
    def keys(self) -> str:
        """Every data key of the domain."""
        return f"{self.domain}/**"

    @property
    def caches(self) -> str:
        """Every transient-local cache of the domain (``@adv`` is a verbatim chunk: ``**`` skips it)."""
        return f"{self.domain}/**/@adv/**"

    @property
    def tokens(self) -> str:
        """Every ROS liveliness token of the domain."""
        return f"@ros2_lv/{self.domain}/**"


@dataclass(frozen=True)
class Unit:
    """One process of the processes engine: its label, the nodes it runs, its command line after ``--``.

    ``names`` are the liveliness names of its nodes (a controller group runs several); ``args``
    its command line after ``python -m agents``.
    """

    label: str
    names: tuple[str, ...]
    args: tuple[str, ...]
    robots: tuple[str, ...] = ()


def cores() -> int:
    """The CPUs this process may run on (its affinity, not the machine's count)."""
    try:
        return len(os.sched_getaffinity(0)) or 1
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def auto_grouping(followers: int, cpus: int | None = None) -> int:
    """Controllers per process that give one controller process per CPU core."""
    cpus = cpus or cores()
    return max(1, -(-followers // cpus))


@dataclass(frozen=True)
class RunGraph:
    """Every node of one run (:func:`run_graph`), in the processes engine's start order."""

    keys: Keys
    nodes: tuple[NodeSpec, ...]
    #: what the launcher puts (it is the router's session: not a node, outside the access rules)
    launcher: tuple[str, ...]
    #: the ROS side of the run (``run.ros2``), None without a bridge
    ros2: RosAccess | None = None

    @property
    def names(self) -> list[str]:
        """Every node's name."""
        return [n.name for n in self.nodes]

    def node(self, name: str) -> NodeSpec:
        """The node called ``name`` (KeyError if the run has none)."""
        for n in self.nodes:
            if n.name == name:
                return n
        raise KeyError(name)

    def needed(self) -> list[str]:
        """The nodes the first tick waits for (every node but the world and the viewer)."""
        return [n.name for n in self.nodes if n.needed]

    def of_robot(self, robot: str) -> str:
        """The node that commands ``robot``."""
        return next(n.name for n in self.nodes if robot in n.robots)

    def putter(self, key: str) -> list[str]:
        """The nodes (and ``launcher``) that may put ``key``."""
        out = [n.name for n in self.nodes if n.may_put(key)]
        return out + (["launcher"] if any(key_matches(p, key) for p in self.launcher) else [])

    def instant_order(self) -> dict[str, int]:
        """Each key a node puts -> its place among the messages of one instant (the recording's order).

        The world first (an instant starts with its poses), then the nodes in this graph's
        order, each node's keys in the order it declares them; a key two nodes put, in the
        first's place.  Processes' messages come in whatever order they come: written in this
        one, every engine's recording reads the same by log time.
        """
        out: dict[str, int] = {}
        world = [n for n in self.nodes if n.kind == "world"]
        for n in world + [n for n in self.nodes if n.kind != "world"]:
            for key in n.puts:
                out.setdefault(key, len(out))
        return out

    def units(
        self,
        per: int,
        skip: tuple[str, ...] = (),
        common: tuple[str, ...] = (),
        extra: Mapping[str, tuple[str, ...]] | None = None,
    ) -> list[Unit]:
        """The processes of the processes engine, in start order (the world last: it is the clock).

        Followers' controllers go ``per`` to a process (0: one controller process per core);
        nodes in ``skip`` (external: started by someone else) have none, but for the world.
        ``common`` are the arguments every node gets after its kind, ``extra`` a kind's own.
        """
        more = dict(extra or {})
        alone = [n for n in self.nodes if n.kind not in ("controller", "world") and n.name not in skip]
        units = [Unit(n.name, (n.name,), (n.kind, *common, *more.get(n.kind, ())), n.robots) for n in alone]
        ctrls = [n for n in self.nodes if n.kind == "controller" and n.name not in skip]
        per = per or auto_grouping(sum(1 for n in self.nodes if n.kind == "controller"))
        for i in range(0, len(ctrls), per):
            group = ctrls[i : i + per]
            robots = tuple(r for n in group for r in n.robots)
            label = group[0].name if len(group) == 1 else f"controllers-{robots[0]}-{robots[-1]}"
            args = ("controller", *common, "--robot", ",".join(robots))
            units.append(Unit(label, tuple(n.name for n in group), args, robots))
        units.append(Unit("world", ("world",), ("world", *common)))
        return units


#: a number as wide as a pose's or a time's can be as JSON: a sign, 17 digits (metres, radians
#: and seconds of a run are under 1000 and over 0.001 in magnitude, or exactly 0)
_WIDEST = -123.45678901234567


def ready_size(cfg: Config) -> int:
    """Bytes of the largest ``radio/ready`` the run can send (0: no radio).

    Every plan of a tick to everyone who hears its sender, each ``mpc.horizon`` poses of the
    widest numbers.
    """
    hears = cfg.listening()
    if not hears:
        return 0
    plan = [[_WIDEST] * 3] * cfg.mpc.horizon

    big = 10**9

    def sent(robot: str) -> dict:
        return {"t": _WIDEST, "tick": big, "robot": robot, "plan": plan}

    plans = {r: [sent(s) for s in heard] for r, heard in hears.items()}
    ready = {
        "t": _WIDEST,
        "tick": big,
        "plans": plans,
        "sent": big,
        "lost": big,
        "dropped": big,
        "missing": big,
    }
    return len(encode(ready))


def check_sizes(cfg: Config) -> None:
    """Every message the run can send fits the limit of one (else a one-line ConfigError naming the keys)."""
    size = ready_size(cfg)
    if size > MAX_PAYLOAD:
        links = sum(len(v) for v in cfg.listening().values())
        raise ConfigError(
            f"radio: a tick's radio/ready can hold {links} plans of mpc.horizon = {cfg.mpc.horizon} poses, "
            f"{size} bytes, over the {MAX_PAYLOAD}-byte limit of a message: fewer followers "
            f"(platoon.followers = {cfg.platoon.followers}), a shorter horizon, or fewer links "
            f"(platoon.topology, radio.listen)"
        )


def run_graph(cfg: Config, keys: Keys, *, viewer: bool = True) -> RunGraph:
    """The node graph of the run ``cfg`` describes (``viewer``: with a viewer node).

    A config whose messages cannot be built is refused here (:func:`check_sizes`).
    """
    check_sizes(cfg)
    names = robot_names(cfg.platoon.followers)
    hears = cfg.listening()
    heard = set(senders(hears, names))
    events = bool(cfg.events)
    ranged = any(math.isfinite(link.range) for link in cfg.links().values())
    k = keys
    ros = _ros_access(cfg, names)

    def own(name: str, *puts: str) -> tuple[str, ...]:
        return (*puts, k.node(name))

    nodes = [NodeSpec("recorder", "recorder", takes=(k.all,))]
    nodes.append(
        NodeSpec("camera", "camera", puts=own("camera", k.camera_poses, k.camera_ready),
                 serves=(k.camera_ready,), takes=(k.world_poses, k.clock))
    )  # fmt: skip
    if hears:
        takes = (k.plan("*"), k.timing, k.clock, *((k.world_poses,) if ranged else ()))
        nodes.append(NodeSpec("radio", "radio", puts=own("radio", k.radio_ready),
                              serves=(k.radio_ready,), takes=takes, spare=True))  # fmt: skip
    lead_puts = own("leader", k.cmd("leader"), *((k.plan("leader"),) if "leader" in heard else ()))
    lead_takes = (k.clock, k.done, *((k.world_poses,) if "leader" in heard else ()))
    nodes.append(NodeSpec("leader", "leader", ("leader",), lead_puts, takes=lead_takes, spare=True))
    if viewer:
        nodes.append(NodeSpec("viewer", "viewer", puts=own("viewer", k.viewer), serves=(k.viewer,),
                              takes=(k.all,), spare=True, needed=False))  # fmt: skip
    for me in names[1:]:
        name = f"controller-{me}"
        puts = own(name, k.cmd(me), k.diagnostics(me), *((k.plan(me),) if me in heard else ()))
        takes = (k.camera_poses, k.camera_ready)
        takes += (k.radio_ready,) if me in hears else ()
        takes += (k.topology,) if events else ()
        tokens = (ros.tokens,) if ros is not None and me in ros.driven else ()
        nodes.append(NodeSpec(name, "controller", (me,), puts, takes=takes, spare=True, tokens=tokens))
    world_puts: tuple[str, ...] = (k.world_poses, k.events, k.done, k.clock, k.camera_ready, k.timing)
    world_puts += (k.topology,) if events else ()
    world_takes = (k.cmd("*"), k.stop, k.brake)
    # Ground truth served too where a ranged radio reads it: a restarted radio takes the poses
    # of the tick under way from there (they were put before it came).
    serves = (k.clock, *((k.topology,) if events else ()), *((k.world_poses,) if hears and ranged else ()))
    nodes.append(NodeSpec("world", "world", puts=own("world", *world_puts), serves=serves,
                          takes=world_takes, needed=False))  # fmt: skip
    if ros is not None:
        nodes.insert(1, _bridge(ros, k))
    launcher = (k.stop, k.brake, k.clock, k.camera_ready, k.done, *((k.radio_ready,) if hears else ()),
                *((k.fault,) if cfg.faults else ()))  # fmt: skip
    return RunGraph(keys, tuple(nodes), launcher, ros)


def _ros_access(cfg: Config, names: list[str]) -> RosAccess | None:
    """The ROS side of a run with a bridge (``run.ros2`` >= 0); a follower driven from ROS needs one."""
    driven = tuple(r for r in names[1:] if cfg.for_robot(r).controller.kind == "ros2")
    if cfg.run.ros2 < 0:
        if driven:
            raise ConfigError(
                f'robots.{driven[0]}.controller.kind = "ros2" needs the ROS 2 bridge: '
                "run.ros2 = DOMAIN (--ros2 DOMAIN)"
            )
        return None
    # platoon.io.ros2_view needs the ros2 extra: imported only for a run that asks for a bridge.
    try:
        from platoon.io.ros2 import topic_key
        from platoon.io.ros2_view import TOPIC_TYPES, run_topics
    except ImportError as exc:
        raise ConfigError(
            f"run.ros2 (--ros2) needs rosbags and xxhash ({(exc.name or '?').split('.')[0]} is missing): "
            "pip install 'platoon[ros2]'"
        ) from None

    topics = run_topics(names)
    cmd = TOPIC_TYPES["/<robot>/cmd_vel"]
    commands = tuple(topic_key(cfg.run.ros2, f"/{r}/cmd_vel", cmd) for r in driven)
    return RosAccess(cfg.run.ros2, topics, commands, driven)


def _bridge(ros: RosAccess, k: Keys) -> NodeSpec:
    """The bridge: it puts its topics' keys (a transient-local one's cache answers below it)."""
    from platoon.io.ros2 import topic_key
    from platoon.io.ros2_view import QOS

    puts = tuple(topic_key(ros.domain, t, ty) for t, ty in ros.topics.items())
    # A transient-local topic's cache answers under its key's verbatim @adv chunk, on the key itself.
    cached = [topic_key(ros.domain, t, ros.topics[t]) for t in QOS if t in ros.topics]
    serves = tuple(x for key in cached for x in (f"{key}/@adv/**", key))
    takes = (k.all,)  # in order, as the recorder takes them: the tick's poses before its clock
    return NodeSpec(
        "ros2",
        "ros2",
        puts=(*puts, k.node("ros2")),
        serves=serves,
        takes=takes,
        spare=True,
        tokens=(ros.tokens,),
    )
