"""Leader node: on each clock tick, the wheel speeds of the leader path (``leader.profile``).

When someone hears it over the radio (issue 27) it also sends its plan before its command: its
scripted commands over the horizon rolled (Eq. 4) from its true pose at the tick.
"""

from __future__ import annotations

import numpy as np

from agents.common import NodeContext
from platoon.config import Config
from platoon.control.leaders import leader_path
from platoon.io.messages import Keys, encode, parse, poses
from platoon.io.transport import Bus, Subscription
from platoon.io.wire import in_sequence
from platoon.problem.model import exact_step


class LeaderPlan:
    """The leader's plan each tick: its path's commands rolled from its true pose (world/poses).

    Parameters
    ----------
    cfg : Config
    truth : Subscription
        ``world/poses``: the leader's own pose, as a robot knows it from its odometry.
    """

    def __init__(self, cfg: Config, truth: Subscription) -> None:
        self.cfg, self.truth = cfg, truth
        self.prof = leader_path(cfg)
        self.mine = cfg.for_robot("leader").robot
        heard_by = [r for r, v in cfg.listening().items() if "leader" in v]
        self.horizon = max(cfg.for_robot(r).mpc.horizon for r in heard_by)
        self.pose: np.ndarray | None = None
        self.pose_t = -1.0

    def take(self, payload: bytes) -> None:
        """One ``world/poses`` message: the leader's pose in it, if newer."""
        for robot, msg in poses(payload) or []:
            if robot == "leader" and msg is not None and msg["t"] > self.pose_t:
                self.pose, self.pose_t = np.array([msg["x"], msg["y"], msg["theta"]]), msg["t"]

    def at(self, t: float, wait: bool = True) -> list[list[float]] | None:
        """The plan made at ``t`` [s]: the poses for t + Ts .. t + N Ts.

        Lockstep, the pose at ``t`` is out before the tick; a leader that joined late (``wait``
        false) rolls from the newest it has, and has no plan before it has any.
        """
        while (s := self.truth.try_recv()) is not None:
            self.take(s[1])
        while wait and self.pose_t < t - 1e-9:
            self.take(self.truth.recv()[1])
        if self.pose is None:
            return None
        Ts, r, l = self.cfg.mpc.Ts, self.mine.r, self.mine.l
        pose, out = self.pose, []
        for j in range(self.horizon):
            pose = exact_step(pose, np.array(self.prof.wheels(t + j * Ts, r, l)), Ts, r, l)
            out.append([float(v) for v in pose])
        return out


def run(cfg: Config, bus: Bus, keys: Keys, *, joining: bool = False) -> int:
    """Answer every clock tick with the leader's command until the run ends; returns 0."""
    prof = leader_path(cfg)
    mine = cfg.for_robot("leader").robot  # its own wheels, in a heterogeneous platoon
    clock = bus.subscribe(keys.clock)
    done = bus.subscribe(keys.done)
    cmd_key = keys.cmd("leader")
    bus.declare_publisher(cmd_key)
    heard = any("leader" in v for v in cfg.listening().values())
    planner = LeaderPlan(cfg, bus.subscribe(keys.world_poses)) if heard else None
    if planner is not None:
        bus.declare_publisher(keys.plan("leader"))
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
        if planner is not None:  # before the command: the radio waits for the commanded's plans
            ahead = planner.at(msg["t"], wait=not joining)
            plan = {"t": msg["t"], "tick": msg["tick"], "robot": "leader", "plan": ahead}
            bus.put(keys.plan("leader"), encode(plan))
        bus.put(cmd_key, encode({"t": msg["t"], "tick": msg["tick"], "omega_l": wl, "omega_r": wr}))


def main(ctx: NodeContext) -> int:
    """The leader process: :func:`run` on Zenoh."""
    with ctx.bus("leader") as bus:
        return run(ctx.cfg, bus, ctx.keys, joining=ctx.joining)
