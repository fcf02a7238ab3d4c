"""Leader node: on each clock tick, the scripted profile's wheel speeds for the leader robot."""

from __future__ import annotations

from agents.common import NodeContext, in_sequence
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
        node.ready()
        expected = 0
        while True:
            sample = clock.recv()
            while (d := done.try_recv()) is not None:
                if parse(d.payload.to_bytes(), "done") is not None:
                    return 0
            msg = parse(sample.payload.to_bytes(), "clock")
            if not in_sequence(msg, expected, cfg.mpc.Ts):
                continue  # not the next tick: dropped
            expected += 1
            if msg.get("final"):
                return 0
            wl, wr = prof.wheels(msg["t"], cfg.robot.r, cfg.robot.l)
            node.put(cmd_key, encode({"t": msg["t"], "tick": msg["tick"], "omega_l": wl, "omega_r": wr}))
    finally:
        node.close()
