"""Replay: feed a recording's camera frames to fresh controllers and compare their commands.

Each recorded command is recomputed from the frames its diagnostics say it used (own and
predecessor capture times), so lockstep and realtime recordings replay alike.  With other
settings (``overrides``) the same frames answer "what would that controller have done".
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from platoon.config import Config, _apply, _flatten, parse_override
from platoon.controller import from_config as controller_from_config, smooth_frames
from platoon.recording import Recording

__all__ = ["Mismatch", "ReplayResult", "recorded_config", "replay"]


@dataclass
class Mismatch:
    robot: str
    tick: int
    t: float
    recorded: tuple[float, float]
    replayed: tuple[float, float]

    @property
    def error(self) -> float:
        return max(abs(a - b) for a, b in zip(self.recorded, self.replayed))


@dataclass
class ReplayResult:
    """Per robot: commands compared, and every mismatch beyond the tolerance."""

    compared: dict[str, int] = field(default_factory=dict)
    mismatches: list[Mismatch] = field(default_factory=list)
    max_error: dict[str, float] = field(default_factory=dict)
    missing_frames: int = 0

    @property
    def matched(self) -> bool:
        return not self.mismatches and sum(self.compared.values()) > 0

    @property
    def first(self) -> Mismatch | None:
        return min(self.mismatches, key=lambda m: (m.t, m.robot)) if self.mismatches else None


#: Controller settings added after the first recordings, and the value that matches those.
LEGACY_MPC = {"mpc.own_filter": 1.0, "mpc.lead_window": 0.0, "mpc.back_off": "always"}


def recorded_config(rec: Recording, overrides: list[str] | None = None) -> Config:
    """The run's config from the recording's metadata, with ``key=value`` overrides."""
    data = rec.config
    if not data:
        raise ValueError(f"{rec.path}: no config metadata in the recording")
    flat = _flatten(data, f"{rec.path} (metadata)")
    # Recordings made before a controller setting existed replay with the behaviour they had.
    for key, value in LEGACY_MPC.items():
        flat.setdefault(key, value)
    cfg = _apply(Config(), flat, f"{rec.path} (metadata)")
    for item in overrides or []:
        key, value = parse_override(item)
        cfg = _apply(cfg, {key: value}, f"--set {item}")
    return cfg


def _frames(rec: Recording, robot: str) -> dict[float, dict[str, Any]]:
    return {round(m["t"], 9): m for m in rec.topic(f"camera/{robot}/pose")}


def replay(rec: Recording, overrides: list[str] | None = None, tolerance: float = 0.0) -> ReplayResult:
    """Recompute every follower's commands from the recorded frames and compare."""
    cfg = recorded_config(rec, overrides)
    followers = rec.robots("mpc")
    res = ReplayResult()
    for me in followers:
        k = int(me[1:])
        pred = "leader" if k == 1 else f"f{k - 1}"
        own_frames, pred_frames = _frames(rec, me), _frames(rec, pred)
        cmds = {m["tick"]: m for m in rec.topic(f"cmd/{me}")}
        ctrl = controller_from_config(cfg)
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
                used = [pred_frames.get(round(tf, 9)) for tf in d.get("lead_frames", [d["lead_t"]])]
                if own is None or lead is None or None in used:
                    res.missing_frames += 1
                    continue
                lead_xy, _ = smooth_frames(used, math.inf)
                step = ctrl.step(np.array([own["x"], own["y"], own["theta"]]), lead_xy,
                                 now=t, own_t=own["t"], lead_t=lead["t"])
                omega = step.omega
            cmd = cmds.get(tick)
            if cmd is None:
                continue
            rec_w = (float(cmd["omega_l"]), float(cmd["omega_r"]))
            new_w = (float(omega[0]), float(omega[1]))
            res.compared[me] += 1
            err = max(abs(a - b) for a, b in zip(rec_w, new_w))
            res.max_error[me] = max(res.max_error[me], err)
            if err > tolerance or not all(math.isfinite(v) for v in new_w):
                res.mismatches.append(Mismatch(me, tick, t, rec_w, new_w))
    return res
