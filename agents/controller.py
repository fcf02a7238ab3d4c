"""Controller node for one or several followers: camera frames in, a wheel command out every tick.

At each ``camera/ready`` a follower takes its own and its predecessor's newest delivered frames
(from the ``camera/poses`` messages the ready counts; one subscription per process),
gives them to its controller (``controller.kind``, :mod:`platoon.control.protocol`: the hybrid
MPC by default) and publishes the command and diagnostics.  Before its first frames arrive the
hybrid MPC commands a standstill.

``--robot f1,f2,f3`` runs several followers in one process (``run.controllers_per_process``):
each keeps its own Zenoh session, keys and liveliness token, and they step one after the other
on the same ``camera/ready``.  On two cores this saves a process wake-up per follower per tick.
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
from collections import deque
from collections.abc import Mapping
from typing import Any

import numpy as np

from agents.common import NodeContext, robots_of
from platoon.config import Config
from platoon.control.observation import FrameBuffer, observe
from platoon.control.protocol import FollowerPolicy
from platoon.control.registry import build as build_controller
from platoon.io.messages import Keys, encode, finite, parse
from platoon.io.transport import Bus, Inbox
from platoon.io.wire import FrameFeed, in_sequence
from platoon.problem.chain import predecessor, robot_names
from platoon.problem.radio import PlanBook, parse_plan, senders


class FollowerShell:
    """One follower's bus side: its frames, counters and controller (any kind, the protocol's).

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
        self, cfg: Config, bus: Bus, keys: Keys, me: str, ctrl: FollowerPolicy | None = None
    ) -> None:
        self.cfg, self.me, self.pred = cfg, me, predecessor(me)
        self.ctrl = ctrl if ctrl is not None else build_controller(cfg, me)
        warm_up = getattr(self.ctrl, "warm_up", None)
        if callable(warm_up):
            warm_up()  # build the solver's caches now, not in the first ticks
        self.bus = bus
        self.stale = 0
        #: frames dropped before they reached a buffer (a ``camera/ready`` out of sequence)
        self.dropped = 0
        _, field = cfg.layout()
        #: maneuvers (issue 27): who it follows changes with the chain in force
        self.schedule = cfg.schedule() if cfg.events else None
        # Its own frames and its predecessor's; with mpc.avoid = "all" or maneuvers every robot's
        # (so it holds a new predecessor's frames before it switches to it).
        every = cfg.mpc.avoid == "all" or self.schedule is not None
        seen = robot_names(cfg.platoon.followers) if every else [me, self.pred]
        self.frames = {r: FrameBuffer(field) for r in dict.fromkeys([me, self.pred, *seen])}
        #: (start time [s], omega_L, omega_R [rad/s]) of the commands sent, newest last
        self.sent: deque[tuple[float, float, float]] = deque(maxlen=64)
        self.cmd_key, self.diag_key = keys.cmd(me), keys.diagnostics(me)
        bus.declare_publisher(self.cmd_key)
        bus.declare_publisher(self.diag_key)
        hears = cfg.listening()
        #: the plans it holds of the robots it hears over the radio (None: it hears no one)
        self.plans = PlanBook() if me in hears else None
        #: where it sends its plan each tick (None: no one hears it)
        self.plan_key = keys.plan(me) if me in senders(hears, robot_names(cfg.platoon.followers)) else None
        if self.plan_key is not None:
            bus.declare_publisher(self.plan_key)

    def step(self, msg: dict, step_start: float, chain: tuple[str, ...] | None = None) -> None:
        """Answer one ``camera/ready`` (its frames taken): decide, publish.

        ``chain``: the chain in force (maneuvers), from the world's ``topology`` key.
        """
        t, tick = msg["t"], msg["tick"]
        t0 = time.perf_counter()
        pred = self.pred
        extra: dict[str, Any] = {}
        if self.schedule is not None:
            pred, extra = self.schedule.situation(self.me, tick, chain)
        own_buf, pred_buf = self.frames[self.me], self.frames[pred]
        diag = {
            "t": t,
            "tick": tick,
            "dropped": self.dropped + own_buf.dropped + pred_buf.dropped,
            "rejected": own_buf.rejected + pred_buf.rejected,
            "step_start": step_start,
        }
        obs = observe(t, tick, self.me, pred, self.frames, self.sent)
        if self.plans is not None:
            extra["plans"] = self.plans.held()
        if extra:
            obs = dataclasses.replace(obs, extra=extra)
        decision = self.ctrl.decide(obs)
        wl, wr = float(decision.omega[0]), float(decision.omega[1])
        if not finite(wl, wr):
            raise ValueError(
                f"{self.me}'s controller gave wheel speeds {(wl, wr)} at tick {tick}: not finite"
            )
        if self.plan_key is not None:  # before the command: the radio waits for the commanded's plans
            plan = None if decision.plan is None else np.asarray(decision.plan, dtype=float).tolist()
            self.bus.put(self.plan_key, encode({"t": t, "tick": tick, "robot": self.me, "plan": plan}))
        self.sent.append((t, wl, wr))
        diag.update(decision.diagnostics)
        diag["d_des"] = float(decision.d_des)
        if decision.plan is not None and "predicted" not in diag:
            diag["predicted"] = np.asarray(decision.plan, dtype=float).tolist()
        for key, default in (("feasible", True), ("cost", None), ("modes", [])):
            diag.setdefault(key, default)
        if diag.get("status") == "stale":
            self.stale += 1
        self.bus.put(self.cmd_key, encode({"t": t, "tick": tick, "omega_l": wl, "omega_r": wr}))
        diag["solve_ms"] = (time.perf_counter() - t0) * 1e3
        diag["stale_steps"] = self.stale
        self.bus.put(self.diag_key, encode(diag))


#: what :func:`next_message` returns once the run's final ``camera/ready`` came
END = ("", b"")


def next_message(inbox: Inbox, keys: Keys, wait: bool) -> tuple[str, bytes] | None:
    """The next message of ``inbox`` that is not a ``camera/ready``: waited for, or None when none.

    :data:`END` when the world's final ``camera/ready`` comes first: it ends a wait on a node
    that is no more.
    """
    while True:
        item = inbox.get(1.0) if wait else inbox.try_get()
        if item is None:
            if wait:
                continue
            return None
        if item[0] != keys.camera_ready:
            return item
        msg = parse(item[1], "ready")
        if msg is not None and msg.get("final"):
            return END


class RadioFeed:
    """The radio's ``radio/ready`` messages, each plan into the book of the follower it is for.

    Lockstep: a follower's tick waits for the radio's ready of that tick (its plans are all that
    arrive then, so a plan that came early is not used before its tick).  Realtime, or once the
    radio is gone (``on_failure = "brake"``): what has come, without waiting.
    """

    def __init__(self, bus: Bus, keys: Keys, shells: list[FollowerShell], wait: bool, joining: bool) -> None:
        self.keys, self.wait = keys, wait
        #: a restarted controller: the first tick's ready may have gone out before it came
        self.joining = joining
        self.books = {shell.me: shell.plans for shell in shells}
        # The world's final camera/ready ends a wait on a radio that is no more.
        self.inbox = bus.inbox(keys.radio_ready, keys.camera_ready)
        self.tick = -1  # the newest tick whose plans are taken

    def take_until(self, tick: int) -> bool:
        """Take the radio's readies up to ``tick``; False when the run ended meanwhile."""
        wait, self.joining = self.wait and not self.joining, False
        while self.tick < tick:
            item = next_message(self.inbox, self.keys, wait)
            if item is None or item is END:
                return item is None
            msg = parse(item[1], "radio_ready")
            if msg is None or not isinstance(msg["tick"], int):
                continue  # unreadable: not the ready waited for
            if msg.get("final"):
                return False
            if msg.get("gone"):  # the radio was given up: no more waiting
                self.wait = wait = False
            self.tick = max(self.tick, msg["tick"])
            for me, plans in msg["plans"].items():
                book = self.books.get(me)
                if book is not None and isinstance(plans, list):
                    book.take([p for p in plans if parse_plan(p)])
        return True


class ChainFeed:
    """The chain in force (maneuvers), from the world's ``topology`` messages.

    At a tick where the config's schedule changes the chain, a follower waits for the world's
    message of that tick (put before the tick's clock): it learns its new predecessor from it.
    """

    def __init__(self, bus: Bus, keys: Keys, cfg: Config, joining: bool) -> None:
        self.keys = keys
        self.changes = set(cfg.schedule().changes())
        self.inbox = bus.inbox(keys.topology, keys.camera_ready)
        self.chain: tuple[str, ...] | None = None
        self.tick = -1
        if joining:  # the chain in force was announced before it came
            self._take(bus.fetch(keys.topology))

    def _take(self, payload: bytes | None) -> None:
        msg = parse(payload, "topology") if payload is not None else None
        if msg is not None and msg["tick"] > self.tick:
            self.chain, self.tick = tuple(msg["chain"]), msg["tick"]

    def take_until(self, tick: int) -> bool:
        """The chain in force at ``tick``, waited for at a change; False when the run ended meanwhile."""
        while True:
            item = next_message(self.inbox, self.keys, tick in self.changes and self.tick < tick)
            if item is None or item is END:
                return item is None
            self._take(item[1])


def run(
    cfg: Config,
    buses: dict[str, Bus],
    keys: Keys,
    *,
    joining: bool = False,
    controllers: Mapping[str, FollowerPolicy] | None = None,
) -> int:
    """Step every follower of ``buses`` (name -> its own bus) on each ``camera/ready``; returns 0.

    The followers share the first one's subscription to ``camera/ready`` and step in turn.
    ``controllers``: a follower's controller given (driven from outside), not built from the config.
    """
    given = controllers or {}
    shells = [FollowerShell(cfg, bus, keys, me, given.get(me)) for me, bus in buses.items()]
    first = shells[0]
    users: dict[str, list[FrameBuffer]] = {}
    for shell in shells:
        for robot, buf in shell.frames.items():
            users.setdefault(robot, []).append(buf)

    def unreadable() -> None:
        for shell in shells:
            shell.dropped += 1

    frames = FrameFeed(first.bus.subscribe(keys.camera_poses), users, unreadable)
    ready = first.bus.subscribe(keys.camera_ready)
    hearing = [shell for shell in shells if shell.plans is not None]
    radio = RadioFeed(first.bus, keys, hearing, cfg.run.clock == "lockstep", joining) if hearing else None
    chains = ChainFeed(first.bus, keys, cfg, joining) if cfg.events else None
    for shell in shells:
        shell.bus.ready()
    expected = 0 if not joining else None
    # Joining a run under way: the tick the world waits on was announced before we came.
    missed = first.bus.fetch(keys.camera_ready) if joining else None
    while True:
        payload, missed = (missed, None) if missed is not None else (ready.recv()[1], None)
        msg = parse(payload, "ready")
        if (
            msg is None
            or not in_sequence(msg, expected, cfg.mpc.Ts)
            or not all(isinstance(v, (int, float)) for v in msg["frames"].values())
        ):
            for shell in shells:
                shell.dropped += 1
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


def main(ctx: NodeContext) -> int:
    """The controller node: :func:`run` on one bus per follower (its own Zenoh session each)."""
    robots = robots_of(ctx.robot)
    with contextlib.ExitStack() as stack:
        buses: dict[str, Bus] = {me: stack.enter_context(ctx.bus(f"controller-{me}")) for me in robots}
        return run(ctx.cfg, buses, ctx.keys, joining=ctx.joining, controllers=ctx.controllers)
