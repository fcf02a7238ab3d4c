"""A follower's observation as a fixed-size vector: what a learned policy sees (issue 37).

Pure.  Built from the controller protocol's :class:`~platoon.control.protocol.Observation` alone
(what any controller is given), so the environment that trains a policy and the controller that
runs it compute the same numbers.  :data:`FEATURES` names the entries, in order; lengths in
metres, angles in radians, speeds in m/s and rad/s, ages in seconds, all in the follower's own
frame (x ahead, y to its left) at its newest frame of itself:

* ``pred_x``, ``pred_y``: the predecessor's newest frame; ``pred_cos``, ``pred_sin``: its
  heading relative to the follower's;
* ``own_v``, ``own_w``: the follower's speed and turn rate by its last command;
* ``pred_vx``, ``pred_vy``: the predecessor's velocity from its two newest frames;
* ``cmd_l``, ``cmd_r``: the last command's wheel speeds over the wheel limit (-1..1);
* ``gap_error``: the distance to the predecessor's frame minus ``d_des``;
* ``plan_x``, ``plan_y``, ``plan_mask``: where the predecessor's plan (heard over the radio)
  puts it one period ahead, and 1; zeros and 0 without a fresh plan;
* ``own_age``, ``pred_age``: how old the two newest frames are.

Without a frame of itself or of its predecessor every entry is 0 but the ages (``max_age``).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from platoon.control.protocol import Observation

__all__ = ["FEATURES", "features"]

FEATURES = (
    "pred_x", "pred_y", "pred_cos", "pred_sin", "own_v", "own_w", "pred_vx", "pred_vy",
    "cmd_l", "cmd_r", "gap_error", "plan_x", "plan_y", "plan_mask", "own_age", "pred_age",
)  # fmt: skip


def features(obs: Observation, params: Any, d_des: float, max_age: float) -> np.ndarray:
    """The vector (len(:data:`FEATURES`),) float32 of ``obs`` (see the module docstring).

    ``params`` is the follower's :class:`~platoon.problem.params.MPCParams` (its r, l, Ts and wheel
    limit), ``d_des`` [m] its desired distance, ``max_age`` [s] the age given to a missing frame
    and the oldest plan still used.
    """
    out = np.zeros(len(FEATURES), dtype=np.float32)
    own, pred = obs.latest(obs.robot), obs.latest(obs.predecessor)
    out[14] = obs.t - own["t"] if own is not None else max_age
    out[15] = obs.t - pred["t"] if pred is not None else max_age
    if own is None or pred is None:
        return out
    c, s = math.cos(own["theta"]), math.sin(own["theta"])

    def local(x: float, y: float) -> tuple[float, float]:
        dx, dy = x - own["x"], y - own["y"]
        return c * dx + s * dy, -s * dx + c * dy

    out[0], out[1] = local(pred["x"], pred["y"])
    rel = pred["theta"] - own["theta"]
    out[2], out[3] = math.cos(rel), math.sin(rel)
    wl, wr = (obs.commands[-1][1], obs.commands[-1][2]) if obs.commands else (0.0, 0.0)
    out[4], out[5] = params.r * (wl + wr) / 2.0, params.r * (wr - wl) / params.l
    frames = obs.frames.get(obs.predecessor, ())
    if len(frames) >= 2 and frames[-1]["t"] > frames[-2]["t"]:
        a, b = frames[-2], frames[-1]
        dt = b["t"] - a["t"]
        vx, vy = (b["x"] - a["x"]) / dt, (b["y"] - a["y"]) / dt
        out[6], out[7] = c * vx + s * vy, -s * vx + c * vy
    top = max(abs(params.omega_max), abs(params.omega_min), 1e-9)
    out[8], out[9] = wl / top, wr / top
    out[10] = math.hypot(out[0], out[1]) - d_des
    plan = obs.plans.get(obs.predecessor)
    if plan is not None and plan.age <= max_age:
        px, py = plan.at(obs.t + params.Ts, params.Ts)[:2]
        out[11], out[12] = local(px, py)
        out[13] = 1.0
    return out
