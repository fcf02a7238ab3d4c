"""Controller node for one or several followers: camera frames in, a wheel command out every tick.

At each ``camera/ready`` a follower takes its own and its predecessor's newest delivered frames
(from the ``camera/poses`` messages the ready counts; one subscription per process),
rolls its own pose forward over the camera latency by the commands it sent, solves the hybrid
MPC in the moving frame and publishes the command and diagnostics.  Before its first frames
arrive it commands a standstill.

``--robot f1,f2,f3`` runs several followers in one process (``run.controllers_per_process``):
each keeps its own Zenoh session, keys and liveliness token, and they step one after the other
on the same ``camera/ready``.  On two cores this saves a process wake-up per follower per tick.
"""

from __future__ import annotations

import contextlib
import time
from typing import Any

import numpy as np

from agents.common import NodeContext, in_sequence, nice, robots_of
from platoon.config import Config
from platoon.control.controller import from_config as controller_from_config
from platoon.control.observation import FrameBuffer, smooth_frames
from platoon.io.messages import Keys, encode, parse, poses
from platoon.io.transport import Bus, Sample
from platoon.problem.chain import predecessor


def _count(value: Any) -> int:
    return value if isinstance(value, int) and not isinstance(value, bool) else 0


class FollowerShell:
    """One follower's bus side: its frames, counters and controller.

    Parameters
    ----------
    cfg : Config
    bus : Bus
        This follower's own bus (session, keys, liveliness token ``controller-<me>``).
    keys : Keys
    me : str
        The follower, ``f1``, ``f2``, ...
    """

    def __init__(self, cfg: Config, bus: Bus, keys: Keys, me: str) -> None:
        self.cfg, self.me, self.pred = cfg, me, predecessor(me)
        self.ctrl = controller_from_config(cfg)
        self.ctrl.warm_up()  # build the solver's caches now, not in the first ticks
        self.bus = bus
        self.stale = 0
        #: frames dropped before they reached a buffer (a ``camera/ready`` out of sequence)
        self.dropped = 0
        _, field = cfg.layout()
        # Own frames: only the newest is used; the predecessor's newest 16 are averaged.
        self.frames = {me: FrameBuffer(field, size=1), self.pred: FrameBuffer(field)}
        self.cmd_key, self.diag_key = keys.cmd(me), keys.diagnostics(me)
        bus.declare_publisher(self.cmd_key)
        bus.declare_publisher(self.diag_key)

    def step(self, msg: dict, step_start: float) -> None:
        """Answer one ``camera/ready`` (its frames taken): solve, publish."""
        t, tick = msg["t"], msg["tick"]
        t0 = time.perf_counter()
        own_buf, pred_buf = self.frames[self.me], self.frames[self.pred]
        diag = {
            "t": t,
            "tick": tick,
            "dropped": self.dropped + own_buf.dropped + pred_buf.dropped,
            "rejected": own_buf.rejected + pred_buf.rejected,
            "step_start": step_start,
            # The distances of this step [m]: Eq. 13's margin, and the desired one (spacing policy).
            "margin": self.ctrl.params.margin,
            "d_des": self.ctrl.params.desired_distance(self.ctrl.omega_prev),
        }
        own, lead = own_buf.latest, pred_buf.latest
        if own is not None and lead is not None and max(t - own["t"], t - lead["t"]) > self.cfg.mpc.max_age:
            # The view of itself or its predecessor is too old: brake.
            self.stale += 1
            omega = self.ctrl.brake(t)
            diag.update(
                feasible=False, cost=None, modes=[], qps=0, status="stale", own_t=own["t"], lead_t=lead["t"]
            )
        elif own is not None and lead is not None:
            lead_xy, used = smooth_frames(pred_buf.frames, self.cfg.mpc.lead_window)
            step = self.ctrl.step(
                np.array([own["x"], own["y"], own["theta"]]), lead_xy, now=t, own_t=own["t"], lead_t=lead["t"]
            )
            omega = step.omega
            sol = step.solution
            diag.update(
                feasible=bool(sol.feasible),
                cost=sol.cost if sol.feasible else None,
                modes=list(sol.modes),
                qps=int(sol.qps),
                reference=step.reference_world.tolist(),
                predicted=step.predicted_world().tolist(),
                optimal=sol.optimal,
                solver_ms=sol.solve_time * 1e3,
                own_t=own["t"],
                lead_t=lead["t"],
                pose=step.own_pose.tolist(),
                held_back=step.held_back,
                lead_frames=used,
            )
        else:
            omega = self.ctrl.brake(t)
            diag.update(feasible=False, cost=None, modes=[], qps=0, status="no_observation")
        self.bus.put(
            self.cmd_key,
            encode({"t": t, "tick": tick, "omega_l": float(omega[0]), "omega_r": float(omega[1])}),
        )
        diag["solve_ms"] = (time.perf_counter() - t0) * 1e3
        diag["stale_steps"] = self.stale
        self.bus.put(self.diag_key, encode(diag))


class Frames:
    """The process's subscription to ``camera/poses``: each frame to the followers that use it.

    Parameters
    ----------
    bus : Bus
        The bus it subscribes on (the first follower's).
    keys : Keys
    shells : list of FollowerShell
    """

    def __init__(self, bus: Bus, keys: Keys, shells: list[FollowerShell]) -> None:
        self.sub = bus.subscribe(keys.camera_poses)
        self.shells = shells
        #: ``camera/poses`` messages taken (good or not), to match ``camera/ready``'s count
        self.received = 0
        self.users: dict[str, list[FollowerShell]] = {}
        for shell in shells:
            for robot in shell.frames:
                self.users.setdefault(robot, []).append(shell)

    def sync(self, msg: dict[str, Any]) -> None:
        """Joining a run under way: messages sent before ``msg`` went by unseen."""
        self.received = _count(msg.get("batches", 0))

    def take_until(self, msg: dict[str, Any]) -> None:
        """Every ``camera/poses`` message the camera says it sent is in (good or not)."""
        want = _count(msg.get("batches", 0))
        while True:
            while (s := self.sub.try_recv()) is not None:
                self._take(s)
            if self.received >= want:
                return
            self._take(self.sub.recv())

    def _take(self, sample: Sample) -> None:
        self.received += 1
        frames = poses(sample[1])
        if frames is None:  # unreadable: whose frames they were is unknown
            for shell in self.shells:
                shell.dropped += 1
            return
        for robot, frame in frames:
            # Malformed, NaN or outside the field: counted, and the last good estimate stays.
            for shell in self.users.get(robot, ()):
                shell.frames[robot].offer(frame)


def run(cfg: Config, buses: dict[str, Bus], keys: Keys, *, joining: bool = False) -> int:
    """Step every follower of ``buses`` (name -> its own bus) on each ``camera/ready``; returns 0.

    The followers share the first one's subscription to ``camera/ready`` and step in turn.
    """
    shells = [FollowerShell(cfg, bus, keys, me) for me, bus in buses.items()]
    first = shells[0]
    frames = Frames(first.bus, keys, shells)
    ready = first.bus.subscribe(keys.camera_ready)
    for shell in shells:
        shell.bus.ready()
    expected = 0 if not joining else None
    # Joining a run under way: the tick the world waits on was announced before we came.
    missed = first.bus.fetch(keys.camera_ready) if joining else None
    while True:
        payload, missed = (missed, None) if missed is not None else (ready.recv()[1], None)
        msg = parse(payload, "ready")
        if (
            msg is None
            or not in_sequence(msg, expected, cfg.mpc.Ts)
            or not all(isinstance(v, (int, float)) for v in msg["frames"].values())
        ):
            for shell in shells:
                shell.dropped += 1
            continue
        if expected is None:
            frames.sync(msg)
        expected = msg["tick"] + 1
        if msg.get("final"):
            return 0
        frames.take_until(msg)
        for shell in shells:
            shell.step(msg, time.monotonic())


def main(ctx: NodeContext) -> int:
    """The controller process: :func:`run` on one Zenoh session per follower."""
    # The world and the camera are short steps that every controller waits on: a controller
    # yields the core to them (nice +3; the recorder, off the critical path, runs at +10).
    nice(3)
    robots = robots_of(ctx.robot)
    with contextlib.ExitStack() as stack:
        buses: dict[str, Bus] = {me: stack.enter_context(ctx.bus(f"controller-{me}")) for me in robots}
        return run(ctx.cfg, buses, ctx.keys, joining=ctx.joining)
