"""One follower's side of a run, written once: what it holds, what its controller is given, what it says.

A :class:`Follower` holds a follower's inputs (the camera's frames of the robots it watches, the
plans it heard over the radio, the chain in force), builds the
:class:`~platoon.control.protocol.Observation` its controller is given at a tick, and turns the
controller's :class:`~platoon.control.protocol.Decision` into what it sends: its plan (when
someone hears it, before its command), its command and its diagnostics.  The controller node
(``agents.controller``, on either engine), the node SDK (:mod:`platoon.runtime.sdk`) and
``replay`` all go through it, so a follower is the same wherever it runs.

:class:`RadioFeed` and :class:`ChainFeed` take the radio's and the world's messages into the
followers of one process (or one SDK node) as the wire's rules say (:mod:`platoon.io.wire`).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from platoon.config import Config
from platoon.control.observation import FrameBuffer, observe
from platoon.control.protocol import Decision, Observation, situation
from platoon.io.messages import Keys, finite, parse
from platoon.io.transport import Bus, Inbox
from platoon.problem.chain import predecessor, robot_names
from platoon.problem.radio import PlanBook, parse_plan, senders

__all__ = ["END", "ChainFeed", "Follower", "RadioFeed", "next_message"]


class Follower:
    """What follower ``me`` holds and says (see the module docstring).

    Parameters
    ----------
    cfg : Config
    me : str
        The follower, ``f1``, ``f2``, ...
    everyone : bool, optional
        Hold every robot's frames, not only its own and its predecessor's (default: as the
        config needs them: ``mpc.avoid = "all"``, or maneuvers, where it holds a new
        predecessor's frames before it switches to it).
    """

    def __init__(self, cfg: Config, me: str, *, everyone: bool | None = None) -> None:
        self.cfg, self.me, self.pred = cfg, me, predecessor(me)
        names = robot_names(cfg.platoon.followers)
        self.names = tuple(names)
        self.obstacles = tuple(cfg.world.obstacles)
        #: maneuvers (issue 27): who it follows changes with the chain in force
        self.schedule = cfg.schedule() if cfg.events else None
        if everyone is None:
            everyone = cfg.mpc.avoid == "all" or self.schedule is not None
        _, field = cfg.layout()
        seen = names if everyone else [me, self.pred]
        #: per robot it watches, the frames it holds
        self.frames = {r: FrameBuffer(field) for r in dict.fromkeys([me, self.pred, *seen])}
        #: (start time [s], omega_L, omega_R [rad/s]) of the commands sent, newest last
        self.sent: deque[tuple[float, float, float]] = deque(maxlen=64)
        hears = cfg.listening()
        #: the plans it holds of the robots it hears over the radio (None: it hears no one)
        self.plans = PlanBook() if me in hears else None
        #: whether it sends its plan each tick (someone hears it)
        self.sends_plan = me in senders(hears, names)
        #: frames dropped before they reached a buffer (a ``camera/ready`` out of sequence)
        self.dropped = 0
        #: steps its controller answered as stale (its view too old)
        self.stale = 0

    def situation(self, tick: int, chain: Sequence[str] | None = None) -> tuple[str, dict[str, Any]]:
        """Whom it follows at ``tick`` and its role then (maneuvers; ``chain``: the chain in force)."""
        if self.schedule is None:
            return self.pred, {}
        return self.schedule.situation(self.me, tick, tuple(chain) if chain is not None else None)

    def observe(self, t: float, tick: int, chain: Sequence[str] | None = None) -> Observation:
        """What its controller is given at ``tick`` (the frames it holds, taken as fresh)."""
        pred, extra = self.situation(tick, chain)
        if self.plans is not None:
            extra["plans"] = self.plans.held()
        chain = tuple(chain) if chain is not None else self.chain(tick)
        fields = situation(t, self.me, extra, chain, self.obstacles)
        return observe(t, tick, self.me, pred, self.frames, self.sent, **fields)

    def chain(self, tick: int) -> tuple[str, ...]:
        """The chain in force at ``tick`` (the schedule's; the run's order without maneuvers)."""
        return tuple(self.schedule.chain(tick)) if self.schedule is not None else self.names

    def answer(
        self, obs: Observation, decision: Decision
    ) -> tuple[dict[str, Any] | None, dict[str, Any], dict[str, Any]]:
        """(its plan or None, its command, its diagnostics) for ``decision``, the command noted as sent.

        The diagnostics hold everything but machine time (``solve_ms``, ``step_start``: the
        caller's).  A wheel speed that is not finite raises ValueError naming the robot and tick.
        """
        t, tick = obs.t, obs.tick
        wl, wr = float(decision.omega[0]), float(decision.omega[1])
        if not finite(wl, wr):
            raise ValueError(
                f"{self.me}'s controller gave wheel speeds {(wl, wr)} at tick {tick}: not finite"
            )
        predicted = None if decision.plan is None else np.asarray(decision.plan, dtype=float).tolist()
        plan = {"t": t, "tick": tick, "robot": self.me, "plan": predicted} if self.sends_plan else None
        self.sent.append((t, wl, wr))
        own, ahead = self.frames[self.me], self.frames.get(obs.predecessor, self.frames[self.me])
        diag: dict[str, Any] = {
            "t": t,
            "tick": tick,
            "dropped": self.dropped + own.dropped + ahead.dropped,
            "rejected": own.rejected + ahead.rejected,
        }
        diag.update(decision.diagnostics)
        diag["d_des"] = float(decision.d_des)
        if predicted is not None and "predicted" not in diag:
            diag["predicted"] = predicted
        for key, default in (("feasible", True), ("cost", None), ("modes", [])):
            diag.setdefault(key, default)
        if diag.get("status") == "stale":
            self.stale += 1
        diag["stale_steps"] = self.stale
        return plan, {"t": t, "tick": tick, "omega_l": wl, "omega_r": wr}, diag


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

    def __init__(
        self, bus: Bus, keys: Keys, followers: Sequence[Follower], wait: bool, joining: bool
    ) -> None:
        self.keys, self.wait = keys, wait
        #: a restarted controller: the first tick's ready may have gone out before it came
        self.joining = joining
        self.books: Mapping[str, PlanBook | None] = {f.me: f.plans for f in followers}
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
            take(self.books, msg)
        return True


def take(books: Mapping[str, PlanBook | None], ready: Mapping[str, Any]) -> None:
    """The plans of one ``radio/ready`` message into the books of the receivers it names."""
    for me, plans in (ready.get("plans") or {}).items():
        book = books.get(me)
        if book is not None and isinstance(plans, list):
            book.take([p for p in plans if parse_plan(p)])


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
