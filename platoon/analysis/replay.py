"""Replay: feed a recording's camera frames to fresh controllers and compare their commands.

Each recorded command is recomputed from the frames its diagnostics say it used (own and
predecessor capture times), so lockstep and realtime recordings replay alike.  With other
settings (``overrides``) the same frames answer "what would that controller have done".

A different ``mpc.lead_window`` needs other frames of the predecessor: the replay rebuilds, tick
by tick, the frames the controller held (the first ``sent`` frames of the predecessor in the
order they arrived, as ``camera/ready`` counts them, kept as the controller keeps them: good,
inside the field, newer than the newest) and averages over the new window.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from platoon.config import Config, apply_overrides, config_from_dict
from platoon.control.controller import from_config as controller_from_config
from platoon.control.observation import FrameBuffer, smooth_frames
from platoon.io.messages import SCHEMAS, conforms
from platoon.io.recording import Recording
from platoon.problem.chain import predecessor

__all__ = ["Mismatch", "ReplayResult", "recorded_config", "replay"]


@dataclass
class Mismatch:
    """A replayed command that differs from the recorded one [rad/s]."""

    robot: str
    tick: int
    t: float
    recorded: tuple[float, float]
    replayed: tuple[float, float]

    @property
    def error(self) -> float:
        """The larger wheel's difference [rad/s]."""
        return max(abs(a - b) for a, b in zip(self.recorded, self.replayed))


@dataclass
class ReplayResult:
    """Per robot: commands compared, and every mismatch beyond the tolerance."""

    compared: dict[str, int] = field(default_factory=dict)
    mismatches: list[Mismatch] = field(default_factory=list)
    max_error: dict[str, float] = field(default_factory=dict)
    missing_frames: int = 0
    #: ticks the run answered with a time-limited search, where the full one decides otherwise
    #: (reported apart: no mismatch)
    suboptimal: list[Mismatch] = field(default_factory=list)

    @property
    def matched(self) -> bool:
        """Whether every command compared matched (and any was)."""
        return not self.mismatches and sum(self.compared.values()) > 0

    @property
    def first(self) -> Mismatch | None:
        """The earliest mismatch, if any."""
        return min(self.mismatches, key=lambda m: (m.t, m.robot)) if self.mismatches else None


#: Controller settings added after the first recordings, and the value that matches those.
LEGACY_MPC = {"mpc.own_filter": 1.0, "mpc.lead_window": 0.0, "mpc.back_off": "always"}


def recorded_config(rec: Recording, overrides: list[str] | None = None) -> Config:
    """The run's config from the recording's metadata, with ``key=value`` overrides."""
    data = rec.config
    if not data:
        raise ValueError(f"{rec.path}: no config metadata in the recording")
    # Recordings made before a controller setting existed replay with the behaviour they had.
    cfg = config_from_dict(data, f"{rec.path} (metadata)", defaults=LEGACY_MPC)
    return apply_overrides(cfg, overrides)


def _frames(rec: Recording, robot: str) -> dict[float, dict[str, Any]]:
    return {round(m["t"], 9): m for m in rec.topic(f"camera/{robot}/pose")}


def held_frames(rec: Recording, cfg: Config, robot: str) -> dict[int, list[dict[str, Any]]]:
    """Per tick: the frames of ``robot`` that a controller following it held.

    The policy is :class:`platoon.control.observation.FrameBuffer`'s, fed the frames in the
    order they arrived, as many as ``camera/ready`` says were sent.
    """
    _, field_size = cfg.layout()
    arrived = rec.topic(f"camera/{robot}/pose")  # in the order the recorder got them
    held = FrameBuffer(field_size)
    out: dict[int, list[dict[str, Any]]] = {}
    taken = 0
    for ready in sorted(rec.topic("camera/ready"), key=lambda m: m.get("tick", -1)):
        sent = ready.get("sent", {}).get(robot, 0) if isinstance(ready.get("sent"), dict) else 0
        for frame in arrived[taken:sent]:
            held.offer(frame if conforms(frame, SCHEMAS["pose"]) else None)
        taken = max(taken, sent)
        if isinstance(ready.get("tick"), int):
            out[ready["tick"]] = list(held.frames)
    return out


def replay(rec: Recording, overrides: list[str] | None = None, tolerance: float = 0.0) -> ReplayResult:
    """Recompute every follower's commands from the recorded frames and compare."""
    cfg = recorded_config(rec, overrides)
    # Another averaging window takes other frames: rebuild what each controller held.
    rewindow = cfg.mpc.lead_window != recorded_config(rec).mpc.lead_window
    followers = rec.robots("mpc")
    res = ReplayResult()
    for me in followers:
        pred = predecessor(me)
        own_frames, pred_frames = _frames(rec, me), _frames(rec, pred)
        cmds = {m["tick"]: m for m in rec.topic(f"cmd/{me}")}
        ctrl = controller_from_config(cfg, time_budget=0.0)  # the full search, whatever the run had
        held = held_frames(rec, cfg, pred) if rewindow else {}
        res.compared[me] = 0
        res.max_error[me] = 0.0
        for d in sorted(rec.topic(f"mpc/{me}/diagnostics"), key=lambda m: m["tick"]):
            tick, t = d["tick"], d["t"]
            if d.get("status") in ("no_observation", "stale"):
                omega = ctrl.brake(t)
            else:
                own = own_frames.get(round(d["own_t"], 9))
                lead = pred_frames.get(round(d["lead_t"], 9))
                # The frames the controller averaged (recordings before lead_frames: the newest).
                times = d.get("lead_frames", [d["lead_t"]])
                used = held.get(tick, []) if rewindow else [pred_frames.get(round(tf, 9)) for tf in times]
                frames = [f for f in used if f is not None]
                if own is None or lead is None or not used or len(frames) < len(used):
                    res.missing_frames += 1
                    continue
                lead_xy, _ = smooth_frames(frames, cfg.mpc.lead_window if rewindow else math.inf)
                step = ctrl.step(
                    np.array([own["x"], own["y"], own["theta"]]),
                    lead_xy,
                    now=t,
                    own_t=own["t"],
                    lead_t=lead["t"],
                )
                omega = step.omega
            cmd = cmds.get(tick)
            if cmd is None:
                continue
            rec_w = (float(cmd["omega_l"]), float(cmd["omega_r"]))
            new_w = (float(omega[0]), float(omega[1]))
            err = max(abs(a - b) for a, b in zip(rec_w, new_w))
            differs = err > tolerance or not all(math.isfinite(v) for v in new_w)
            if d.get("optimal") is False:
                # The run's time budget ran out at this tick: the full search may well differ.
                # The controller goes on from what the run sent, as the run's did.
                if differs:
                    res.suboptimal.append(Mismatch(me, tick, t, rec_w, new_w))
                    ctrl.record_command(t, np.array(rec_w))
                continue
            res.compared[me] += 1
            res.max_error[me] = max(res.max_error[me], err)
            if differs:
                res.mismatches.append(Mismatch(me, tick, t, rec_w, new_w))
    return res
