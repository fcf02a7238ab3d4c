"""Radio node (issue 27): the plans robots send, delivered over each link's model, per tick.

Senders (the controllers whose robots someone hears, and the leader) publish ``radio/plan/<robot>``
each tick before their command.  At clock tick n the radio sends, link by link
(:class:`platoon.problem.radio.Radio`), the plans made at tick n - 1, then publishes
``radio/ready`` with the plans that arrive at tick n, per receiver; a controller that hears
someone waits for it as it waits for ``camera/ready``.

Lockstep: the plans of tick n - 1 are those of the senders whose commands the world took at that
tick (its ``timing/world``): each sent its plan before its command, so the radio waits for exactly
those and never for a sender that died.  Realtime: the radio sends what has come by the clock.
"""

from __future__ import annotations

import logging
import math
import time

from agents.common import NodeContext
from platoon.config import Config
from platoon.io.messages import Keys, encode, parse, poses
from platoon.io.transport import Bus
from platoon.io.wire import in_sequence
from platoon.problem.chain import robot_names
from platoon.problem.radio import Radio, senders

log = logging.getLogger("agents.radio")


class RadioNode:
    """The radio's loop as methods a test can call.

    Parameters
    ----------
    cfg : Config
    bus : Bus
    keys : Keys
    """

    def __init__(self, cfg: Config, bus: Bus, keys: Keys) -> None:
        self.cfg, self.bus, self.keys = cfg, bus, keys
        self.names = robot_names(cfg.platoon.followers)
        links = cfg.links()
        self.radio = Radio(links, self.names, cfg.sim.seed, cfg.mpc.Ts)
        self.senders = senders(cfg.listening(), self.names)
        self.lockstep = cfg.run.clock == "lockstep"
        self.made: dict[int, dict[str, dict]] = {}  # tick -> sender -> its plan of that tick
        self.took: dict[int, set[str]] = {}  # tick -> robots whose commands the world took
        self.dropped = 0  # unreadable plans, or plans of a tick already sent
        self.missing = 0  # plans waited for in vain (lockstep)
        self.inbox = bus.inbox(keys.plan("*"), keys.timing)
        self.clock = bus.subscribe(keys.clock)
        # Ground truth only for a link with a range (it says who is in reach).
        ranged = any(math.isfinite(link.range) for link in links.values())
        self.truth = bus.subscribe(keys.world_poses) if ranged else None
        self.where: dict[str, tuple[float, float]] = {}
        self.where_t = -1.0
        self.joined_at = -1  # the tick a restarted radio joined at
        self.put_ready = bus.serve_latest(keys.radio_ready)
        bus.ready()

    def take(self, key: str, payload: bytes, sent_up_to: int) -> None:
        """One plan or timing message, into what the radio holds."""
        if key == self.keys.timing:
            msg = parse(payload, "timing")
            if msg is not None:
                self.took[msg["tick"]] = set(msg["arrivals"])
            return
        msg = parse(payload, "plan")
        if msg is None or msg["tick"] <= sent_up_to or msg["robot"] not in self.senders:
            self.dropped += 1
            return
        self.made.setdefault(msg["tick"], {})[msg["robot"]] = msg

    def gather(self, tick: int, sent_up_to: int) -> None:
        """Lockstep: wait until every plan of ``tick`` that the world's commands vouch for is in."""
        patience = time.monotonic() + self.cfg.run.startup_timeout
        while True:
            while (item := self.inbox.try_get()) is not None:
                self.take(item[0], item[1], sent_up_to)
            if tick in self.took:
                need = [s for s in self.senders if s in self.took[tick]]
                if all(s in self.made.get(tick, {}) for s in need):
                    return
            left = patience - time.monotonic()
            if left <= 0:
                self.missing += 1
                return
            item = self.inbox.get(min(left, 1.0))
            if item is not None:
                self.take(item[0], item[1], sent_up_to)

    def positions(self, t: float) -> dict[str, tuple[float, float]] | None:
        """Every robot's true position at ``t`` [s] (None when no link has a range)."""
        if self.truth is None:
            return None
        while self.where_t < t - 1e-9:
            self.take_truth(self.truth.recv()[1])
        return self.where

    def take_truth(self, payload: bytes) -> None:
        """One ground-truth message (``world/poses``) into the positions the radio knows."""
        for robot, msg in poses(payload) or []:
            if msg is not None and robot in self.names:
                self.where[robot] = (msg["x"], msg["y"])
                self.where_t = max(self.where_t, msg["t"])

    def tick(self, n: int, t: float, sent_up_to: int) -> None:
        """Send the plans made before tick ``n`` (in tick, then chain order) and deliver tick n's."""
        # A radio that joined at tick j may have missed plans of j (sent before it came).
        if self.lockstep and n - 1 > self.joined_at and sent_up_to == n - 2:
            self.gather(n - 1, sent_up_to)
        else:
            while (item := self.inbox.try_get()) is not None:
                self.take(item[0], item[1], sent_up_to)
        where = self.positions(t)
        for made in sorted(m for m in self.made if m < n):
            plans = self.made.pop(made)
            for s in self.senders:
                if s in plans and plans[s]["plan"] is not None:
                    self.radio.send(plans[s], where)
        for old in [m for m in self.took if m < n - 1]:
            del self.took[old]
        delivered = self.radio.deliver(n)
        ready = {"t": t, "tick": n, "plans": delivered, "sent": self.radio.sent, "lost": self.radio.lost}
        self.put_ready(encode({**ready, "dropped": self.dropped, "missing": self.missing}))

    def run(self, joining: bool = False) -> int:
        """Answer every clock tick until the run ends; returns 0."""
        expected = None if joining else 0
        sent_up_to = -1  # the newest tick whose plans are sent
        # Restarted: the tick the controllers wait on was announced before it came.
        missed = self.bus.fetch(self.keys.clock) if joining else None
        if joining and self.truth is not None:
            # ... and so were the poses of that tick (the world serves them for a ranged radio)
            truth = self.bus.fetch(self.keys.world_poses)
            if truth is not None:
                self.take_truth(truth)
        while True:
            payload, missed = (missed, None) if missed is not None else (self.clock.recv()[1], None)
            msg = parse(payload, "clock")
            if msg is None or not in_sequence(msg, expected, self.cfg.mpc.Ts):
                self.dropped += 1
                continue
            if expected is None:  # joined a run under way: its plans from here on
                sent_up_to, self.joined_at = msg["tick"] - 1, msg["tick"]
                log.info("joined the run at tick %d", msg["tick"])
            expected = msg["tick"] + 1
            if msg.get("final"):
                self.put_ready(encode({"t": msg["t"], "tick": msg["tick"], "plans": {}, "final": True}))
                return 0
            self.tick(msg["tick"], msg["t"], sent_up_to)
            sent_up_to = msg["tick"] - 1


def main(ctx: NodeContext) -> int:
    """The radio process: :class:`RadioNode` on Zenoh."""
    with ctx.bus("radio") as bus:
        return RadioNode(ctx.cfg, bus, ctx.keys).run(ctx.joining)
