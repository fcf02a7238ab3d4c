"""Controller node for one or several followers: camera frames in, a wheel command out every tick.

At each ``camera/ready`` a follower takes its own and its predecessor's newest delivered frames,
rolls its own pose forward over the camera latency by the commands it sent, solves the hybrid
MPC in the moving frame and publishes the command and diagnostics.  Before its first frames
arrive it commands a standstill.

``--robot f1,f2,f3`` runs several followers in one process (``run.controllers_per_process``):
each keeps its own Zenoh session, keys and liveliness token, and they step one after the other
on the same ``camera/ready``.  On two cores this saves a process wake-up per follower per tick.
"""

from __future__ import annotations

import math
import os
import time
from collections import deque

import numpy as np

from agents.common import NodeContext, in_sequence, settle
from platoon.camera import in_field
from platoon.config import Config
from platoon.controller import from_config as controller_from_config, smooth_frames
from platoon.messages import Keys, encode, parse
from platoon.world import platoon_layout


def predecessor(robot: str) -> str:
    """``f1`` follows ``leader``, ``fk`` follows ``f(k-1)``."""
    k = int(robot[1:])
    return "leader" if k == 1 else f"f{k - 1}"


def _count(value) -> int:
    return value if isinstance(value, int) and not isinstance(value, bool) else 0


class FollowerShell:
    """One follower's bus side: its session, frames, counters and controller."""

    def __init__(self, ctx: NodeContext, me: str) -> None:
        cfg: Config = ctx.cfg
        self.cfg, self.me, self.pred = cfg, me, predecessor(me)
        self.ctrl = controller_from_config(cfg)
        self.ctrl.warm_up()  # build the solver's caches now, not in the first ticks
        keys: Keys = ctx.keys
        self.node = ctx.node(f"controller-{me}")
        self.latest: dict[str, dict] = {}
        self.received = {me: 0, self.pred: 0}
        self.dropped = self.rejected = self.stale = 0
        self.pred_frames: deque[dict] = deque(maxlen=16)  # the predecessor's newest good frames
        _, self.field = platoon_layout(cfg, cfg.platoon.followers)
        self.subs = {me: self.node.subscribe(keys.camera_pose(me)),
                     self.pred: self.node.subscribe(keys.camera_pose(self.pred))}
        self.cmd_key, self.diag_key = keys.cmd(me), keys.diagnostics(me)
        self.node.publisher(self.cmd_key)
        self.node.publisher(self.diag_key)

    def sync(self, msg: dict) -> None:
        """Joining a run under way: frames sent before ``msg`` went by unseen."""
        for robot in self.received:
            self.received[robot] = _count(msg.get("sent", {}).get(robot, 0))

    def _take(self, robot: str, sample) -> None:
        self.received[robot] += 1
        frame = parse(sample.payload.to_bytes(), "pose")
        if frame is None:
            self.dropped += 1  # malformed or NaN: the last good estimate stays
        elif not in_field(frame["x"], frame["y"], self.field):
            self.rejected += 1  # outside the field
        elif robot not in self.latest or frame["t"] > self.latest[robot]["t"]:
            self.latest[robot] = frame
            if robot == self.pred:
                self.pred_frames.append(frame)

    def step(self, msg: dict, step_start: float) -> None:
        """Answer one ``camera/ready``: take the frames it announces, solve, publish."""
        t, tick = msg["t"], msg["tick"]
        sent = msg.get("sent", {})
        for robot, sub in self.subs.items():
            want = _count(sent.get(robot, 0))
            # Every frame the camera says it sent is in before the step (good or not).
            while True:
                while (s := sub.try_recv()) is not None:
                    self._take(robot, s)
                if self.received[robot] >= want:
                    break
                self._take(robot, sub.recv())
        t0 = time.perf_counter()
        diag = {"t": t, "tick": tick, "dropped": self.dropped, "rejected": self.rejected,
                "step_start": step_start}
        me, pred, latest = self.me, self.pred, self.latest
        seen = me in latest and pred in latest
        if seen and max(t - latest[me]["t"], t - latest[pred]["t"]) > self.cfg.mpc.max_age:
            # The view of itself or its predecessor is too old: brake.
            self.stale += 1
            omega = self.ctrl.brake(t)
            diag.update(feasible=False, cost=None, modes=[], qps=0, status="stale",
                        own_t=latest[me]["t"], lead_t=latest[pred]["t"])
        elif seen:
            own, lead = latest[me], latest[pred]
            lead_xy, used = smooth_frames(self.pred_frames, self.cfg.mpc.lead_window)
            step = self.ctrl.step(np.array([own["x"], own["y"], own["theta"]]), lead_xy,
                                  now=t, own_t=own["t"], lead_t=lead["t"])
            omega = step.omega
            sol = step.solution
            th = step.own_pose[2]
            c, s = math.cos(th), math.sin(th)
            rl = sol.reference[0]
            ref = [step.own_pose[0] + c * rl[0] - s * rl[1], step.own_pose[1] + s * rl[0] + c * rl[1],
                   th + rl[2]]
            diag.update(feasible=bool(sol.feasible), cost=sol.cost if sol.feasible else None,
                        modes=list(sol.modes), qps=int(sol.qps), reference=ref,
                        own_t=own["t"], lead_t=lead["t"], pose=step.own_pose.tolist(),
                        held_back=step.held_back, lead_frames=used)
        else:
            omega = self.ctrl.brake(t)
            diag.update(feasible=False, cost=None, modes=[], qps=0, status="no_observation")
        self.node.put(self.cmd_key, encode({"t": t, "tick": tick, "omega_l": float(omega[0]),
                                            "omega_r": float(omega[1])}))
        diag["solve_ms"] = (time.perf_counter() - t0) * 1e3
        diag["stale_steps"] = self.stale
        self.node.put(self.diag_key, encode(diag))

    def close(self) -> None:
        self.node.close()


def robots_of(spec: str | None) -> list[str]:
    """``"f1"`` or ``"f1,f2,f3"`` as a list; ValueError for anything else."""
    robots = [r.strip() for r in (spec or "").split(",") if r.strip()]
    if not robots or any(not (r.startswith("f") and r[1:].isdigit() and int(r[1:]) >= 1) for r in robots):
        raise ValueError(f"controller needs --robot f1, f2, ... (or f1,f2,...); got {spec!r}")
    if len(set(robots)) != len(robots):
        raise ValueError(f"--robot names a follower twice: {spec!r}")
    return robots


def main(ctx: NodeContext) -> int:
    cfg = ctx.cfg
    # The world and the camera are short steps that every controller waits on: a controller
    # yields the core to them (nice +3; the recorder, off the critical path, runs at +10).
    try:
        os.nice(3)
    except OSError:
        pass
    shells: list[FollowerShell] = []
    try:
        for me in robots_of(ctx.robot):
            shells.append(FollowerShell(ctx, me))
        first = shells[0]
        ready = first.node.subscribe(ctx.keys.camera_ready)
        settle()
        for shell in shells:
            shell.node.ready()
        expected = 0 if not ctx.joining else None
        # Joining a run under way: the tick the world waits on was announced before we came.
        missed = first.node.fetch(ctx.keys.camera_ready) if ctx.joining else None
        while True:
            payload, missed = (missed, None) if missed is not None else (ready.recv().payload.to_bytes(), None)
            msg = parse(payload, "ready")
            if (not in_sequence(msg, expected, cfg.mpc.Ts)
                    or not all(isinstance(v, (int, float)) for v in msg["frames"].values())):
                for shell in shells:
                    shell.dropped += 1
                continue
            if expected is None:
                for shell in shells:
                    shell.sync(msg)
            expected = msg["tick"] + 1
            if msg.get("final"):
                return 0
            for shell in shells:
                shell.step(msg, time.monotonic())
    finally:
        for shell in shells:
            shell.close()
