"""Controller node for one or several followers: camera frames in, a wheel command out every tick.

At each ``camera/ready`` a follower takes its own and its predecessor's newest delivered frames
(from the ``camera/poses`` messages the ready counts; one subscription per process), its
:class:`~platoon.io.follower.Follower` gives them to its controller (``controller.kind``,
:mod:`platoon.control.protocol`: the hybrid MPC by default) and it publishes the plan (if heard),
command and diagnostics.  Before its first frames arrive the hybrid MPC commands a standstill.

``--robot f1,f2,f3`` runs several followers in one process (``run.controllers_per_process``):
each keeps its own Zenoh session, keys and liveliness token, and they step one after the other
on the same ``camera/ready``.  On two cores this saves a process wake-up per follower per tick.
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Callable, Mapping

from agents.common import NodeContext, robots_of, step_timer
from platoon.config import Config
from platoon.control.checks import decide_checked
from platoon.control.observation import FrameBuffer
from platoon.control.protocol import FollowerPolicy
from platoon.control.registry import build as build_controller
from platoon.errors import ControllerError
from platoon.io.follower import ChainFeed, Follower, RadioFeed
from platoon.io.messages import Keys, encode, parse, read_once
from platoon.io.transport import Bus
from platoon.io.wire import FrameFeed, in_sequence

log = logging.getLogger("agents.controller")


class FollowerShell:
    """One follower's bus side: its :class:`~platoon.io.follower.Follower` and controller (any kind).

    Parameters
    ----------
    cfg : Config
    bus : Bus
        This follower's own bus (session, keys, liveliness token ``controller-<me>``).
    keys : Keys
    me : str
        The follower, ``f1``, ``f2``, ...
    ctrl : FollowerPolicy, optional
        Its controller (default: built from the config, ``controller.kind``).
    """

    def __init__(
        self,
        cfg: Config,
        bus: Bus,
        keys: Keys,
        me: str,
        ctrl: FollowerPolicy | None = None,
        timer: Callable[[float], contextlib.AbstractContextManager[None]] | None = None,
    ) -> None:
        self.me, self.follower = me, Follower(cfg, me)
        mine = cfg.for_robot(me)
        self.horizon, self.step_timeout = mine.mpc.horizon, mine.controller.step_timeout
        #: how a decide is given its time (a node process: SIGALRM; the one-process engine: its watchdog)
        self.timer = timer or (lambda seconds: contextlib.nullcontext())
        self.ctrl = ctrl if ctrl is not None else build_controller(cfg, me)
        warm_up = getattr(self.ctrl, "warm_up", None)
        if callable(warm_up):
            warm_up()  # build the solver's caches now, not in the first ticks
        self.bus = bus
        self.cmd_key, self.diag_key = keys.cmd(me), keys.diagnostics(me)
        bus.declare_publisher(self.cmd_key)
        bus.declare_publisher(self.diag_key)
        #: where it sends its plan each tick (None: no one hears it)
        self.plan_key = keys.plan(me) if self.follower.sends_plan else None
        if self.plan_key is not None:
            bus.declare_publisher(self.plan_key)

    def step(self, msg: dict, step_start: float, chain: tuple[str, ...] | None = None) -> None:
        """Answer one ``camera/ready`` (its frames taken): decide, publish.

        ``chain``: the chain in force (maneuvers), from the world's ``topology`` key.
        """
        t0 = time.perf_counter()
        obs = self.follower.observe(msg["t"], msg["tick"], chain)
        with self.timer(self.step_timeout):
            decision = decide_checked(self.ctrl, obs, self.horizon)
        plan, cmd, diag = self.follower.answer(obs, decision)
        if plan is not None:  # before the command: the radio waits for the commanded's plans
            self.bus.put(self.plan_key or "", encode(plan))
        self.bus.put(self.cmd_key, encode(cmd))
        diag["step_start"], diag["solve_ms"] = step_start, (time.perf_counter() - t0) * 1e3
        self.bus.put(self.diag_key, encode(diag))


def run(
    cfg: Config,
    buses: dict[str, Bus],
    keys: Keys,
    *,
    joining: bool = False,
    controllers: Mapping[str, FollowerPolicy] | None = None,
    timer: Callable[[float], contextlib.AbstractContextManager[None]] | None = None,
) -> int:
    """Step every follower of ``buses`` (name -> its own bus) on each ``camera/ready``; returns 0.

    The followers share the first one's subscription to ``camera/ready`` and step in turn.
    ``controllers``: a follower's controller given (driven from outside), not built from the config.
    """
    given = controllers or {}
    shells = [FollowerShell(cfg, bus, keys, me, given.get(me), timer) for me, bus in buses.items()]
    followers = [shell.follower for shell in shells]
    first = shells[0]
    users: dict[str, list[FrameBuffer]] = {}
    for f in followers:
        for robot, buf in f.frames.items():
            users.setdefault(robot, []).append(buf)

    def unreadable() -> None:
        for f in followers:
            f.dropped += 1

    frames = FrameFeed(first.bus.subscribe(keys.camera_poses), users, unreadable)
    ready = first.bus.subscribe(keys.camera_ready)
    hearing = [f for f in followers if f.plans is not None]
    radio = RadioFeed(first.bus, keys, hearing, cfg.run.clock == "lockstep", joining) if hearing else None
    chains = ChainFeed(first.bus, keys, cfg, joining) if cfg.events else None
    for shell in shells:
        shell.bus.ready()
    expected = 0 if not joining else None
    # Joining a run under way: the tick the world waits on was announced before we came.
    missed = first.bus.fetch(keys.camera_ready) if joining else None
    while True:
        payload, missed = (missed, None) if missed is not None else (ready.recv()[1], None)
        msg = _ready(payload)
        if msg is None or not in_sequence(msg, expected, cfg.mpc.Ts):
            for f in followers:
                f.dropped += 1
            continue
        if expected is None:
            frames.sync(msg)
        expected = msg["tick"] + 1
        if msg.get("final"):
            return 0
        frames.take_until(msg)
        if radio is not None and not radio.take_until(msg["tick"]):
            return 0  # the run ended while it waited for the radio
        if chains is not None and not chains.take_until(msg["tick"]):
            return 0
        for shell in shells:
            shell.step(msg, time.monotonic(), chains.chain if chains is not None else None)


@read_once
def _ready(payload: bytes) -> dict | None:
    """A ``camera/ready`` message, None if it is not one or a frame count is not a number.

    Read once per payload (:func:`~platoon.io.messages.read_once`): a tick's frame counts are
    as many as robots, and the one-process engine's followers get the same bytes.
    """
    msg = parse(payload, "ready")
    if msg is not None and not all(isinstance(v, (int, float)) for v in msg["frames"].values()):
        return None
    return msg


def main(ctx: NodeContext) -> int:
    """The controller node: :func:`run` on one bus per follower (its own Zenoh session each)."""
    robots = robots_of(ctx.robot)
    # A node process gives each decide its controller.step_timeout by SIGALRM; in the one-process
    # engine its watchdog does (it owns SIGALRM there).
    timer = step_timer() if ctx.open_bus is None else None
    with contextlib.ExitStack() as stack:
        buses: dict[str, Bus] = {me: stack.enter_context(ctx.bus(f"controller-{me}")) for me in robots}
        controllers = dict(ctx.controllers)
        try:
            for me in robots:
                if me not in controllers and ctx.cfg.for_robot(me).controller.kind == "ros2":
                    # Driven from ROS 2: the ros2 extra's code, loaded only by a run that has such a robot.
                    from agents.ros2 import driven

                    controllers[me], node = driven(ctx.cfg, buses[me], me)
                    stack.callback(node.close)
            return run(ctx.cfg, buses, ctx.keys, joining=ctx.joining, controllers=controllers, timer=timer)
        except ControllerError as exc:
            # Said on the node's own key before it exits, so the run's last line says what was wrong.
            me = exc.robot if exc.robot in buses else robots[0]
            name, bus = f"controller-{me}", buses[me]
            bus.put(ctx.keys.node(name), encode({**ctx.provenance(name), "error": str(exc)}))
            log.error("%s", exc)
            return 1
