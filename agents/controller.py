"""Controller node for one follower: camera frames in, a wheel command out every tick.

At each ``camera/ready`` it takes its own and its predecessor's newest delivered frames, rolls
its own pose forward over the camera latency by the commands it sent, solves the hybrid MPC in
the moving frame and publishes the command and diagnostics.  Before its first frames arrive it
commands a standstill.
"""

from __future__ import annotations

import math
import time
from collections import deque

import numpy as np

from agents.common import NodeContext, in_sequence
from platoon.controller import from_config as controller_from_config, smooth_frames
from platoon.messages import encode, parse
from platoon.world import platoon_layout


def predecessor(robot: str) -> str:
    """``f1`` follows ``leader``, ``fk`` follows ``f(k-1)``."""
    k = int(robot[1:])
    return "leader" if k == 1 else f"f{k - 1}"


def main(ctx: NodeContext) -> int:
    cfg = ctx.cfg
    me = ctx.robot
    if me is None or not me.startswith("f") or not me[1:].isdigit():
        raise ValueError(f"controller needs --robot f1, f2, ...; got {me!r}")
    pred = predecessor(me)
    ctrl = controller_from_config(cfg)
    keys = ctx.keys
    node = ctx.node(f"controller-{me}")
    latest: dict[str, dict] = {}
    received = {me: 0, pred: 0}
    dropped = rejected = stale = 0
    pred_frames: deque[dict] = deque(maxlen=16)  # the predecessor's newest good frames
    _, (field_w, field_h) = platoon_layout(cfg, cfg.platoon.followers)
    max_age = cfg.mpc.max_age
    try:
        own_sub = node.subscribe(keys.camera_pose(me))
        pred_sub = node.subscribe(keys.camera_pose(pred))
        ready = node.subscribe(keys.camera_ready)
        cmd_key, diag_key = keys.cmd(me), keys.diagnostics(me)
        node.publisher(cmd_key)
        node.publisher(diag_key)
        node.ready()
        subs = {me: own_sub, pred: pred_sub}
        expected = 0 if not ctx.joining else None
        # Joining a run under way: the tick the world waits on was announced before we came.
        missed = node.fetch(keys.camera_ready) if ctx.joining else None
        while True:
            payload, missed = (missed, None) if missed is not None else (ready.recv().payload.to_bytes(), None)
            msg = parse(payload, "ready")
            if (not in_sequence(msg, expected, cfg.mpc.Ts)
                    or not all(isinstance(v, (int, float)) for v in msg["frames"].values())):
                dropped += 1
                continue
            if expected is None:
                # Joining a run under way: frames sent before now went by unseen.
                for robot in received:
                    n = msg.get("sent", {}).get(robot, 0)
                    received[robot] = n if isinstance(n, int) and not isinstance(n, bool) else 0
            expected = msg["tick"] + 1
            if msg.get("final"):
                return 0
            t, tick = msg["t"], msg["tick"]
            sent = msg.get("sent", {})
            for robot, sub in subs.items():
                want = sent.get(robot, 0)
                want = want if isinstance(want, int) and not isinstance(want, bool) else 0

                def take(sample, robot=robot) -> None:
                    nonlocal dropped, rejected
                    received[robot] += 1
                    frame = parse(sample.payload.to_bytes(), "pose")
                    if frame is None:
                        dropped += 1  # malformed or NaN: the last good estimate stays
                    elif not (-0.5 <= frame["x"] <= field_w + 0.5 and -0.5 <= frame["y"] <= field_h + 0.5):
                        rejected += 1  # outside the field
                    elif robot not in latest or frame["t"] > latest[robot]["t"]:
                        latest[robot] = frame
                        if robot == pred:
                            pred_frames.append(frame)

                # Every frame the camera says it sent is in before the step (good or not).
                while True:
                    while (s := sub.try_recv()) is not None:
                        take(s)
                    if received[robot] >= want:
                        break
                    take(sub.recv())
            t0 = time.perf_counter()
            diag = {"t": t, "tick": tick, "dropped": dropped, "rejected": rejected}
            seen = me in latest and pred in latest
            if seen and max(t - latest[me]["t"], t - latest[pred]["t"]) > max_age:
                # The view of itself or its predecessor is too old: brake.
                stale += 1
                omega = ctrl.brake(t)
                diag.update(feasible=False, cost=None, modes=[], qps=0, status="stale",
                            own_t=latest[me]["t"], lead_t=latest[pred]["t"])
            elif seen:
                own, lead = latest[me], latest[pred]
                lead_xy, used = smooth_frames(pred_frames, cfg.mpc.lead_window)
                step = ctrl.step(np.array([own["x"], own["y"], own["theta"]]), lead_xy,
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
                omega = ctrl.brake(t)
                diag.update(feasible=False, cost=None, modes=[], qps=0, status="no_observation")
            node.put(cmd_key, encode({"t": t, "tick": tick, "omega_l": float(omega[0]),
                                      "omega_r": float(omega[1])}))
            diag["solve_ms"] = (time.perf_counter() - t0) * 1e3
            diag["stale_steps"] = stale
            node.put(diag_key, encode(diag))
    finally:
        node.close()
