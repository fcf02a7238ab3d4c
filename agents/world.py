"""World node: the clock master, applying wheel commands to the pymunk world.

It publishes ground truth at every physics substep, and collision events.

Lockstep: tick n starts when its clock message goes out and ends when every robot's command for
tick n is in.  Realtime: ticks start every Ts of wall time; a command not in by ``deadline * Ts``
is a deadline miss (the robot keeps its previous command) and is counted.
"""

from __future__ import annotations

import logging
import time

import numpy as np

from agents.common import NodeContext, expected_nodes
from platoon.config import Config
from platoon.control.chain import robot_names
from platoon.io.messages import Keys, encode, parse
from platoon.io.transport import Bus, Sample
from platoon.sim.world import World, clip_command

log = logging.getLogger("agents.world")


def run(cfg: Config, bus: Bus, keys: Keys) -> int:
    """Run the clock and the world to the end; returns 0, or 1 when the run failed or stopped."""
    names = robot_names(cfg.platoon.followers)
    w = cfg.world
    world = World.from_config(cfg)
    Ts = cfg.mpc.Ts
    dt = Ts / w.substeps
    ticks = int(round(cfg.sim.duration / Ts))
    realtime = cfg.run.clock == "realtime"
    index = {n: i for i, n in enumerate(names)}
    commands = np.zeros((len(names), 2))
    misses = 0
    missed: list = []  # [tick, robots] of each deadline miss
    collisions = 0
    dropped = 0
    # Commands and stop requests in one queue: the world blocks on it, never spins.
    inbox = bus.inbox(keys.cmd("*"), keys.stop, keys.brake)
    # camera/ready, to tell a camera that sent nothing from controllers that did not answer.
    ready_sub = bus.subscribe(keys.camera_ready)
    last_tick = {n: 0 for n in names}  # newest tick each robot commanded
    braked: set[str] = set()
    #: robots whose node died under on_failure = "brake": standing, no longer waited for
    released: set[str] = set()
    limit = cfg.robot.omega_max
    saturated: dict[str, int] = {}  # per robot: commands clipped to the wheel limit
    stop_reason = None
    pose_keys = [keys.world_pose(n) for n in names]
    for k in pose_keys:
        bus.declare_publisher(k)
    put_clock = bus.serve_latest(keys.clock)
    bus.ready()

    def publish_poses(t: float) -> None:
        for i, n in enumerate(names):
            x, y, th = world.poses[i].tolist()
            bus.put(pose_keys[i], encode({"t": t, "x": x, "y": y, "theta": th, "robot": n}))

    pending: list[Sample] = []  # commands seen while looking for a stop

    def take_control(key: str, payload: bytes, t: float) -> None:
        """A stop request ends the run; a brake request releases robots (they stand)."""
        nonlocal stop_reason
        if key == keys.stop:
            req = parse(payload, "stop")
            if req is not None:
                stop_reason = req["reason"]
            return
        req = parse(payload, "brake")
        robots = [r for r in req["robots"] if r in index and r not in released] if req else []
        if req and robots:
            released.update(robots)
            commands[[index[r] for r in robots]] = 0.0
            bus.put(keys.events, encode({"t": t, "kind": "brake", "robots": robots, "reason": req["reason"]}))

    def stop_requested(t: float) -> bool:
        while (item := inbox.try_get()) is not None:
            if item[0] in (keys.stop, keys.brake):
                take_control(item[0], item[1], t)
            else:
                pending.append(item)
        return stop_reason is not None

    def next_command(timeout: float, t: float) -> Sample | None:
        """The next command within ``timeout`` [s]; None on timeout, a stop or a brake request."""
        if pending:
            return pending.pop(0)
        deadline = time.monotonic() + timeout
        while True:
            item = inbox.get(deadline - time.monotonic())
            if item is None:
                return None
            if item[0] not in (keys.stop, keys.brake):
                return item
            take_control(item[0], item[1], t)
            return None  # the caller looks again at what it still waits for

    ready_tick = -1  # the newest tick the camera said it had sent the frames of

    def camera_sent(tick: int) -> bool:
        """Whether the camera's ready for ``tick`` has come (its frames of the tick are out)."""
        nonlocal ready_tick
        while (s := ready_sub.try_recv()) is not None:
            msg = parse(s[1], "ready")
            if msg is not None:
                ready_tick = max(ready_tick, msg["tick"])
        return ready_tick >= tick

    def finish(t: float, tick: int, reason: str, **extra: object) -> None:
        """Tell every node the run is over: a final tick, then the done message."""
        final = {"t": t, "tick": tick, "final": True}
        bus.put(keys.clock, encode(final))
        bus.put(keys.camera_ready, encode({**final, "frames": {}}))
        done = {
            "t": t,
            "tick": tick,
            "reason": reason,
            "deadline_misses": misses,
            "missed": missed[:100],
            "collisions": collisions,
            "dropped": dropped,
            "saturated_commands": sum(saturated.values()),
            **extra,
        }
        bus.put(keys.done, encode(done))

    def stopped(t: float, tick: int) -> int:
        """Brake every robot and end the run on a stop request; exit code 1."""
        world.wheels[:] = 0.0
        publish_poses(t)
        bus.put(keys.events, encode({"t": t, "kind": "stop", "robots": names, "reason": stop_reason}))
        finish(t, tick, f"stopped: {stop_reason}")
        return 1

    expected = expected_nodes(cfg.platoon.followers)
    missing = bus.wait_alive(expected, cfg.run.startup_timeout, until=lambda: stop_requested(0.0))
    if stop_reason is not None:  # a node died while the others were coming up
        return stopped(0.0, 0)
    if missing:
        # The nodes that did come are told the run is over at once, so they end now.
        log.error("nodes missing after %.1f s: %s", cfg.run.startup_timeout, missing)
        finish(0.0, 0, f"nodes missing: {missing}", missing=missing)
        return 1
    publish_poses(0.0)
    wall0 = time.monotonic()

    for tick in range(ticks):
        t = round(tick * Ts, 9)
        if stop_requested(t):
            return stopped(t, tick)
        put_clock(encode({"t": t, "tick": tick}))
        sent = time.monotonic()
        arrivals: dict[str, float] = {}
        have: set[str] = set()
        # The deadline runs from when the tick actually went out: a world that woke late
        # is not a controller's miss.
        deadline = max(wall0 + tick * Ts, time.monotonic()) + cfg.run.deadline * Ts
        # A node being restarted gets the start-up allowance, not the tick's.
        allowance = cfg.run.startup_timeout if cfg.run.on_failure == "restart" else cfg.run.cmd_timeout
        patience = time.monotonic() + allowance
        waited = False
        while len(have | released) < len(names):
            # Lockstep waits in slices of cmd_timeout up to its allowance; realtime to the deadline.
            until = deadline if realtime else min(patience, time.monotonic() + cfg.run.cmd_timeout)
            item = next_command(until - time.monotonic(), t)
            if item is None:
                now = time.monotonic()
                late = sorted(set(names) - have - released)
                if stop_reason is not None:
                    break  # handled at the next tick's start
                if now < until:
                    continue  # a brake request: look again at whom it waits for
                if realtime:
                    misses += len(late)
                    missed.append([tick, late])
                    break
                if now < patience:
                    if not waited:  # say whom it waits for (the launcher's stall check names them)
                        waited = True
                        waiting = {"t": t, "kind": "waiting", "tick": tick, "robots": late}
                        bus.put(keys.events, encode(waiting))
                    continue
                failed = late if camera_sent(tick) else ["camera"]
                what = "no frames from the camera" if failed == ["camera"] else f"no command from {late}"
                finish(t, tick, what, failed=failed)
                return 1
            key, payload = item
            msg = parse(payload, "command")
            robot = key.rsplit("/", 1)[-1]
            if msg is None or robot not in index:
                dropped += 1  # malformed, NaN or infinite, or not a robot of the run
                continue
            if msg["tick"] != tick or robot in released:
                continue  # a late command of an earlier tick, or of a robot braked for good
            wheels = (msg["omega_l"], msg["omega_r"])
            clipped = clip_command(wheels, limit)
            if clipped != wheels:
                saturated[robot] = saturated.get(robot, 0) + 1
            commands[index[robot]] = clipped
            arrivals[robot] = time.monotonic()
            have.add(robot)
            last_tick[robot] = tick
        timing = {"t": t, "tick": tick, "sent": sent, "arrivals": arrivals}
        if saturated:
            timing["saturated"] = dict(saturated)  # per robot, commands clipped so far
        bus.put(keys.timing, encode(timing))
        camera_sent(tick)  # drained every tick: the queue holds one message a tick
        if realtime:
            # Command watchdog: a robot whose newest command is too old is braked.
            for n in names:
                stale = n in released or tick - last_tick[n] >= cfg.run.watchdog_periods
                if stale:
                    commands[index[n]] = 0.0
                    if n not in braked:
                        braked.add(n)
                        bus.put(keys.events, encode({"t": t, "kind": "watchdog_brake", "robots": [n]}))
                else:
                    braked.discard(n)
        if stop_reason is not None:
            continue  # the loop's head brakes everything and ends the run
        for s in range(w.substeps):
            for a, b in world.advance(commands, dt):
                collisions += 1
                bus.put(
                    keys.events,
                    encode({"t": round(t + (s + 1) * dt, 9), "kind": "collision", "robots": [a, b]}),
                )
            publish_poses(round(t + (s + 1) * dt, 9))
        if realtime:
            pause = wall0 + (tick + 1) * Ts - time.monotonic()
            if pause > 0:
                time.sleep(pause)
    t_end = round(ticks * Ts, 9)
    if stop_requested(t_end):
        return stopped(t_end, ticks)
    finish(t_end, ticks, "duration")
    return 0


def main(ctx: NodeContext) -> int:
    """The world process: :func:`run` on Zenoh."""
    with ctx.bus("world") as bus:
        return run(ctx.cfg, bus, ctx.keys)
