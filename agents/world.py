"""World node: the clock master, applying wheel commands to the pymunk world.

It publishes ground truth at every physics substep (every robot's in one message), and collision
events.

Lockstep: tick n starts when its clock message goes out and ends when every robot's command for
tick n is in.  Realtime: ticks start every Ts of wall time; a command not in by ``deadline * Ts``
is a deadline miss (the robot keeps its previous command) and is counted.
"""

from __future__ import annotations

import logging
import time
from functools import partial

import numpy as np

from agents.common import NodeContext
from platoon.config import Config
from platoon.io.graph import run_graph
from platoon.io.messages import Keys, encode, finite, parse, poses_payload
from platoon.io.transport import Bus, Sample
from platoon.problem.chain import robot_names
from platoon.sim.world import World, clip_command

log = logging.getLogger("agents.world")


class WorldNode:
    """The world's loop as methods a test can call: each tick, collect commands, step, publish.

    Parameters
    ----------
    cfg : Config
    bus : Bus
        The world's bus (it declares its subscriptions and publishers here, then its token).
    keys : Keys
    """

    def __init__(self, cfg: Config, bus: Bus, keys: Keys) -> None:
        self.cfg, self.bus, self.keys = cfg, bus, keys
        self.names = robot_names(cfg.platoon.followers)
        self.index = {n: i for i, n in enumerate(self.names)}
        #: each robot's physical wheel limit [rad/s] (its own, in a heterogeneous platoon)
        self.limit = {n: cfg.for_robot(n).robot.omega_max for n in self.names}
        self.world = World.from_config(cfg)
        self.Ts = cfg.mpc.Ts
        self.realtime = cfg.run.clock == "realtime"
        self.commands = np.zeros((len(self.names), 2))
        self.misses = 0
        self.missed: list = []  # [tick, robots] of each deadline miss
        self.collisions = 0
        self.dropped = 0
        self.last_tick = {n: 0 for n in self.names}  # newest tick each robot commanded
        self.braked: set[str] = set()  # robots the realtime watchdog holds at zero
        #: robots whose node died under on_failure = "brake": standing, no longer waited for
        self.released: set[str] = set()
        self.saturated: dict[str, int] = {}  # per robot: commands clipped to the wheel limit
        self.stop_reason: str | None = None
        self.pending: list[Sample] = []  # commands seen while looking for a stop
        self.wall0 = 0.0
        # Commands and control requests in one queue: the world blocks on it, never spins.
        self.inbox = bus.inbox(keys.cmd("*"), keys.stop, keys.brake)
        bus.declare_publisher(keys.world_poses)
        served = keys.world_poses in run_graph(cfg, keys, viewer=False).node("world").serves
        self.put_poses = bus.serve_latest(keys.world_poses) if served else partial(bus.put, keys.world_poses)
        self.put_clock = bus.serve_latest(keys.clock)
        #: maneuvers: the chain in force, published at the start and at each change (issue 27)
        self.schedule = cfg.schedule() if cfg.events else None
        self.changes = set(self.schedule.changes()) if self.schedule is not None else set()
        self.put_topology = bus.serve_latest(keys.topology) if self.schedule is not None else None
        bus.ready()

    # ------------------------------------------------------------------ what comes in
    def take_control(self, key: str, payload: bytes, t: float) -> None:
        """A stop request ends the run; a brake request releases robots (they stand)."""
        if key == self.keys.stop:
            req = parse(payload, "stop")
            if req is not None:
                self.stop_reason = req["reason"]
            return
        req = parse(payload, "brake")
        robots = [r for r in req["robots"] if r in self.index and r not in self.released] if req else []
        if req and robots:
            self.released.update(robots)
            self.commands[[self.index[r] for r in robots]] = 0.0
            event = {"t": t, "kind": "brake", "robots": robots, "reason": req["reason"]}
            self.bus.put(self.keys.events, encode(event))

    def stop_requested(self, t: float) -> bool:
        """Whether a stop was asked for (control requests taken, commands kept for later)."""
        while (item := self.inbox.try_get()) is not None:
            if item[0] in (self.keys.stop, self.keys.brake):
                self.take_control(item[0], item[1], t)
            else:
                self.pending.append(item)
        return self.stop_reason is not None

    def next_command(self, timeout: float, t: float) -> Sample | None:
        """The next command within ``timeout`` [s]; None on timeout, a stop or a brake request."""
        if self.pending:
            return self.pending.pop(0)
        deadline = time.monotonic() + timeout
        item = self.inbox.get(deadline - time.monotonic())
        if item is None or item[0] not in (self.keys.stop, self.keys.brake):
            return item
        self.take_control(item[0], item[1], t)
        return None  # the caller looks again at what it still waits for

    def take_command(self, item: Sample, tick: int, have: set[str], arrivals: dict[str, float]) -> None:
        """One command: checked, for this tick, clipped to the wheel limit, counted."""
        key, payload = item
        msg = parse(payload, "command")
        robot = key.rsplit("/", 1)[-1]
        if msg is None or robot not in self.index:
            self.dropped += 1  # malformed, NaN or infinite, or not a robot of the run
            return
        if msg["tick"] != tick or robot in self.released:
            return  # a late command of an earlier tick, or of a robot braked for good
        wheels = (msg["omega_l"], msg["omega_r"])
        clipped = clip_command(wheels, self.limit[robot])
        if clipped != wheels:
            self.saturated[robot] = self.saturated.get(robot, 0) + 1
        self.commands[self.index[robot]] = clipped
        arrivals[robot] = time.monotonic()
        have.add(robot)
        self.last_tick[robot] = tick

    def collect(self, tick: int, t: float, arrivals: dict[str, float]) -> None:
        """Wait for tick ``tick``'s commands: until they are in, missed (realtime) or a stop came."""
        cfg = self.cfg
        have: set[str] = set()
        # The deadline runs from when the tick actually went out: a world that woke late is not a
        # controller's miss.  Lockstep waits for as long as it takes: a slow machine is not a
        # fault (the bytes must not depend on its load).  After run.cmd_timeout it says whom it
        # waits for (a "waiting" event); a node that is gone or hung is the launcher's to find
        # (its liveliness, its process, run.stall_timeout), and it stops or brakes the run.
        deadline = max(self.wall0 + tick * self.Ts, time.monotonic()) + cfg.run.deadline * self.Ts
        waited = False
        # Lockstep waits in slices of cmd_timeout; realtime to the deadline.
        until = deadline if self.realtime else time.monotonic() + cfg.run.cmd_timeout
        while len(have | self.released) < len(self.names):
            item = self.next_command(until - time.monotonic(), t)
            if item is not None:
                self.take_command(item, tick, have, arrivals)
                continue
            now = time.monotonic()
            late = sorted(set(self.names) - have - self.released)
            if self.stop_reason is not None:
                return None  # handled at the next tick's start
            if now < until:
                continue  # a brake request: look again at whom it waits for
            if self.realtime:
                self.misses += len(late)
                self.missed.append([tick, late])
                return None
            if not waited:  # say whom it waits for (the launcher's stall check names them)
                waited = True
                waiting = {"t": t, "kind": "waiting", "tick": tick, "robots": late}
                self.bus.put(self.keys.events, encode(waiting))
            until = now + cfg.run.cmd_timeout
        return None

    # ------------------------------------------------------------------ what goes out
    def publish_poses(self, t: float) -> None:
        """Ground truth of every robot at ``t``, in one message (recorded per robot)."""
        poses = []
        for n, (x, y, th) in zip(self.names, self.world.poses.tolist()):
            if not finite(x, y, th):  # the physics blew up: a bug, not a message to send
                raise ValueError(f"the pose of {n} at t = {t} s is not finite: {(x, y, th)}")
            poses.append(encode({"t": t, "x": x, "y": y, "theta": th, "robot": n}))
        self.put_poses(poses_payload(t, poses))

    def watchdog(self, tick: int, t: float) -> None:
        """Realtime: a robot whose newest command is too old (or whose node is gone) is braked."""
        for n in self.names:
            if n in self.released or tick - self.last_tick[n] >= self.cfg.run.watchdog_periods:
                self.commands[self.index[n]] = 0.0
                if n not in self.braked:
                    self.braked.add(n)
                    self.bus.put(self.keys.events, encode({"t": t, "kind": "watchdog_brake", "robots": [n]}))
            else:
                self.braked.discard(n)

    def advance(self, t: float) -> None:
        """One control period of physics, ground truth and collisions published per substep."""
        dt = self.Ts / self.cfg.world.substeps
        for s in range(self.cfg.world.substeps):
            at = round(t + (s + 1) * dt, 9)
            for a, b in self.world.advance(self.commands, dt):
                self.collisions += 1
                self.bus.put(self.keys.events, encode({"t": at, "kind": "collision", "robots": [a, b]}))
            self.publish_poses(at)

    def finish(self, t: float, tick: int, reason: str, **extra: object) -> None:
        """Tell every node the run is over: a final tick, then the done message."""
        final = {"t": t, "tick": tick, "final": True}
        self.bus.put(self.keys.clock, encode(final))
        self.bus.put(self.keys.camera_ready, encode({**final, "frames": {}}))
        done = {
            "t": t,
            "tick": tick,
            "reason": reason,
            "deadline_misses": self.misses,
            "missed": self.missed[:100],
            "collisions": self.collisions,
            "dropped": self.dropped,
            "saturated_commands": sum(self.saturated.values()),
            **extra,
        }
        self.bus.put(self.keys.done, encode(done))

    def stopped(self, t: float, tick: int) -> int:
        """Brake every robot and end the run on a stop request; exit code 1."""
        self.world.wheels[:] = 0.0
        self.publish_poses(t)
        event = {"t": t, "kind": "stop", "robots": self.names, "reason": self.stop_reason}
        self.bus.put(self.keys.events, encode(event))
        self.finish(t, tick, f"stopped: {self.stop_reason}")
        return 1

    # ------------------------------------------------------------------ the loop
    def run(self) -> int:
        """Run the clock and the world to the end; returns 0, or 1 when the run failed or stopped."""
        cfg, Ts = self.cfg, self.Ts
        ticks = int(round(cfg.sim.duration / Ts))
        expected = run_graph(cfg, self.keys).needed()
        missing = self.bus.wait_alive(
            expected, cfg.run.startup_timeout, until=lambda: self.stop_requested(0.0)
        )
        if self.stop_reason is not None:  # a node died while the others were coming up
            return self.stopped(0.0, 0)
        if missing:
            # The nodes that did come are told the run is over at once, so they end now.
            log.error("nodes missing after %.1f s: %s", cfg.run.startup_timeout, missing)
            self.finish(0.0, 0, f"nodes missing: {missing}", missing=missing)
            return 1
        self.publish_poses(0.0)
        self.wall0 = time.monotonic()
        for tick in range(ticks):
            t = round(tick * Ts, 9)
            if self.stop_requested(t):
                return self.stopped(t, tick)
            if tick in self.changes and self.schedule is not None and self.put_topology is not None:
                # Before the tick's clock: the followers wait for it at a change.
                chain = list(self.schedule.chain(tick))
                self.put_topology(encode({"t": t, "tick": tick, "chain": chain}))
            self.put_clock(encode({"t": t, "tick": tick}))
            sent = time.monotonic()
            arrivals: dict[str, float] = {}
            self.collect(tick, t, arrivals)
            timing = {"t": t, "tick": tick, "sent": sent, "arrivals": arrivals}
            if self.saturated:
                timing["saturated"] = dict(self.saturated)  # per robot, commands clipped so far
            self.bus.put(self.keys.timing, encode(timing))
            if self.realtime:
                self.watchdog(tick, t)
            if self.stop_reason is not None:
                continue  # the loop's head brakes everything and ends the run
            self.advance(t)
            if self.realtime:
                pause = self.wall0 + (tick + 1) * Ts - time.monotonic()
                if pause > 0:
                    time.sleep(pause)
        t_end = round(ticks * Ts, 9)
        if self.stop_requested(t_end):
            return self.stopped(t_end, ticks)
        self.finish(t_end, ticks, "duration")
        return 0


def run(cfg: Config, bus: Bus, keys: Keys) -> int:
    """Run the clock and the world to the end; returns 0, or 1 when the run failed or stopped."""
    return WorldNode(cfg, bus, keys).run()


def main(ctx: NodeContext) -> int:
    """The world process: :func:`run` on Zenoh."""
    with ctx.bus("world") as bus:
        return run(ctx.cfg, bus, ctx.keys)
