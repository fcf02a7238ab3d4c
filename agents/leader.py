"""Leader node: on each clock tick, the wheel speeds of the leader path (``leader.profile``)."""

from __future__ import annotations

from agents.common import NodeContext
from platoon.config import Config
from platoon.control.leaders import leader_path
from platoon.io.messages import Keys, encode, parse
from platoon.io.transport import Bus
from platoon.io.wire import in_sequence


def run(cfg: Config, bus: Bus, keys: Keys, *, joining: bool = False) -> int:
    """Answer every clock tick with the leader's command until the run ends; returns 0."""
    prof = leader_path(cfg)
    mine = cfg.for_robot("leader").robot  # its own wheels, in a heterogeneous platoon
    clock = bus.subscribe(keys.clock)
    done = bus.subscribe(keys.done)
    cmd_key = keys.cmd("leader")
    bus.declare_publisher(cmd_key)
    bus.ready()
    expected = 0 if not joining else None
    missed = bus.fetch(keys.clock) if joining else None  # the tick announced before we came
    while True:
        payload, missed = (missed, None) if missed is not None else (clock.recv()[1], None)
        while (d := done.try_recv()) is not None:
            if parse(d[1], "done") is not None:
                return 0
        msg = parse(payload, "clock")
        if msg is None or not in_sequence(msg, expected, cfg.mpc.Ts):
            continue  # not the next tick: dropped
        expected = msg["tick"] + 1
        if msg.get("final"):
            return 0
        wl, wr = prof.wheels(msg["t"], mine.r, mine.l)
        bus.put(cmd_key, encode({"t": msg["t"], "tick": msg["tick"], "omega_l": wl, "omega_r": wr}))


def main(ctx: NodeContext) -> int:
    """The leader process: :func:`run` on Zenoh."""
    with ctx.bus("leader") as bus:
        return run(ctx.cfg, bus, ctx.keys, joining=ctx.joining)
