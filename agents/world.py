"""World node: the clock master.  Applies wheel commands, advances the pymunk world, publishes
ground truth at every physics substep and collision events.

Lockstep: tick n starts when its clock message goes out and ends when every robot's command for
tick n is in.  Realtime: ticks start every Ts of wall time; a command not in by ``deadline * Ts``
is a deadline miss (the robot keeps its previous command) and is counted.
"""

from __future__ import annotations

import time

import numpy as np

from agents.common import NodeContext, expected_nodes, wait_alive
from platoon.messages import encode, parse
from platoon.world import World, platoon_layout


def _recv_until(sub, deadline: float):
    """The next sample, or None once the wall-clock ``deadline`` has passed."""
    while True:
        sample = sub.try_recv()
        if sample is not None or time.monotonic() > deadline:
            return sample
        time.sleep(5e-5)


def main(ctx: NodeContext) -> int:
    cfg = ctx.cfg
    names = ctx.names
    poses, _ = platoon_layout(cfg, cfg.platoon.followers)
    w = cfg.world
    world = World(names, poses, r=cfg.robot.r, l=cfg.robot.l, robot_radius=w.robot_radius,
                  lag=w.lag, radius_error=w.radius_error, slip=w.slip)
    Ts = cfg.mpc.Ts
    dt = Ts / w.substeps
    ticks = int(round(cfg.sim.duration / Ts))
    realtime = cfg.run.clock == "realtime"
    keys = ctx.keys
    node = ctx.node("world")
    index = {n: i for i, n in enumerate(names)}
    commands = np.zeros((len(names), 2))
    misses = 0
    missed: list = []  # [tick, robots] of each deadline miss
    collisions = 0
    dropped = 0
    try:
        cmds = node.subscribe(keys.cmd("*"))
        pose_keys = [keys.world_pose(n) for n in names]
        for k in pose_keys:
            node.publisher(k)
        node.ready()
        missing = wait_alive(node, expected_nodes(cfg.platoon.followers), cfg.run.startup_timeout)
        if missing:
            node.put(keys.done, encode({"t": 0.0, "tick": 0, "reason": f"nodes missing: {missing}"}))
            return 1

        def publish_poses(t: float) -> None:
            for i, n in enumerate(names):
                x, y, th = world.poses[i].tolist()
                node.put(pose_keys[i], encode({"t": t, "x": x, "y": y, "theta": th, "robot": n}))

        publish_poses(0.0)
        wall0 = time.monotonic()
        for tick in range(ticks):
            t = round(tick * Ts, 9)
            node.put(keys.clock, encode({"t": t, "tick": tick}))
            have: set[str] = set()
            # The deadline runs from when the tick actually went out: a world that woke late
            # is not a controller's miss.
            deadline = max(wall0 + tick * Ts, time.monotonic()) + cfg.run.deadline * Ts
            while len(have) < len(names):
                if realtime:
                    left = deadline - time.monotonic()
                    sample = None
                    while left > 0 and sample is None:
                        sample = cmds.try_recv()
                        if sample is None:
                            time.sleep(min(left, 2e-4))
                            left = deadline - time.monotonic()
                    if sample is None:
                        misses += len(names) - len(have)
                        missed.append([tick, sorted(set(names) - have)])
                        break
                else:
                    sample = _recv_until(cmds, time.monotonic() + cfg.run.cmd_timeout)
                    if sample is None:
                        late = sorted(set(names) - have)
                        node.put(keys.done, encode({"t": t, "tick": tick, "reason": f"no command from {late}",
                                                    "failed": late}))
                        return 1
                msg = parse(sample.payload.to_bytes(), "command")
                robot = str(sample.key_expr).rsplit("/", 1)[-1]
                if msg is None or robot not in index:
                    dropped += 1
                    continue
                if msg["tick"] != tick or not all(abs(msg[k]) < 1e6 for k in ("omega_l", "omega_r")):
                    continue  # a late command of an earlier tick
                commands[index[robot]] = (msg["omega_l"], msg["omega_r"])
                have.add(robot)
            for s in range(w.substeps):
                for a, b in world.advance(commands, dt):
                    collisions += 1
                    node.put(keys.events, encode({"t": round(t + (s + 1) * dt, 9), "kind": "collision",
                                                  "robots": [a, b]}))
                publish_poses(round(t + (s + 1) * dt, 9))
            if realtime:
                pause = wall0 + (tick + 1) * Ts - time.monotonic()
                if pause > 0:
                    time.sleep(pause)
        t_end = round(ticks * Ts, 9)
        final = {"t": t_end, "tick": ticks, "final": True}
        node.put(keys.clock, encode(final))
        node.put(keys.camera_ready, encode({**final, "frames": {}}))
        node.put(keys.done, encode({"t": t_end, "tick": ticks, "reason": "duration",
                                    "deadline_misses": misses, "missed": missed[:100],
                                    "collisions": collisions, "dropped": dropped}))
        return 0
    finally:
        node.close()
