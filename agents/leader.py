"""Leader node: on each clock tick, the scripted profile's wheel speeds for the leader robot."""

from __future__ import annotations

from agents.common import NodeContext, in_sequence, settle
from platoon.leader import profile
from platoon.messages import encode, parse


def main(ctx: NodeContext) -> int:
    cfg = ctx.cfg
    prof = profile(cfg.leader.profile)
    node = ctx.node("leader")
    keys = ctx.keys
    try:
        clock = node.subscribe(keys.clock)
        done = node.subscribe(keys.done)
        cmd_key = keys.cmd("leader")
        node.publisher(cmd_key)
        settle()
        node.ready()
        expected = 0 if not ctx.joining else None
        missed = node.fetch(keys.clock) if ctx.joining else None  # the tick announced before we came
        while True:
            payload, missed = (missed, None) if missed is not None else (clock.recv().payload.to_bytes(), None)
            while (d := done.try_recv()) is not None:
                if parse(d.payload.to_bytes(), "done") is not None:
                    return 0
            msg = parse(payload, "clock")
            if not in_sequence(msg, expected, cfg.mpc.Ts):
                continue  # not the next tick: dropped
            expected = msg["tick"] + 1
            if msg.get("final"):
                return 0
            wl, wr = prof.wheels(msg["t"], cfg.robot.r, cfg.robot.l)
            node.put(cmd_key, encode({"t": msg["t"], "tick": msg["tick"], "omega_l": wl, "omega_r": wr}))
    finally:
        node.close()
