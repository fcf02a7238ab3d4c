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

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from platoon.config import Config, ConfigError, apply_overrides, config_from_dict
from platoon.control.observation import FrameBuffer
from platoon.control.policy import policy_source
from platoon.control.registry import build as build_controller
from platoon.control.registry import load_from, resolve, source_of
from platoon.io.follower import Follower
from platoon.io.follower import take as take_plans
from platoon.io.messages import SCHEMAS, conforms
from platoon.io.recording import Recording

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
    #: followers not recomputed, and why (their controller cannot be built here)
    skipped: dict[str, str] = field(default_factory=dict)
    #: what to say before the comparison: a user's module loaded from its recorded path, or
    #: code that differs from the recorded (its sha256), one line each
    notes: list[str] = field(default_factory=list)

    @property
    def matched(self) -> bool:
        """Whether every command compared matched (and any was, or a follower was skipped)."""
        return not self.mismatches and (sum(self.compared.values()) > 0 or bool(self.skipped))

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


def held_frames(
    rec: Recording, cfg: Config, robot: str, fresh: dict[int, int] | None = None
) -> dict[int, list[dict[str, Any]]]:
    """Per tick: the frames of ``robot`` that a controller following it held.

    The policy is :class:`platoon.control.observation.FrameBuffer`'s, fed the frames in the
    order they arrived, as many as ``camera/ready`` says were sent.  ``fresh``, if given, is
    filled with how many of them each tick delivered.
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
            if fresh is not None:
                fresh[ready["tick"]] = held.take_fresh()
    return out


def recorded_chains(rec: Recording) -> list[tuple[int, tuple[str, ...]]]:
    """The chains in force as the world announced them (maneuvers): (from tick, chain), in order."""
    return sorted((m["tick"], tuple(m["chain"])) for m in rec.topic("topology"))


def _chain_at(chains: list[tuple[int, tuple[str, ...]]], tick: int) -> tuple[str, ...] | None:
    return next((c for k, c in reversed(chains) if k <= tick), None)


def _role_frames(d: dict[str, Any], own_frames: dict) -> tuple | None:
    """A maneuver's step out of the chain: the own frame a leaving robot used (none when parked)."""
    if d.get("status") in ("parked", "no_observation"):
        return [], []
    own = own_frames.get(round(d["own_t"], 9)) if isinstance(d.get("own_t"), (int, float)) else None
    return ([own], []) if own is not None else None


def _guarded(d: dict[str, Any], frames: dict[str, dict]) -> dict[str, dict] | None:
    """The other robots' frames a step guarded against (its ``others``); None if one is missing."""
    out = {}
    for r, t in (d.get("others") or {}).items():
        f = frames.get(r, {}).get(round(t, 9))
        if f is None:
            return None
        out[r] = f
    return out


def _mpc_frames(d: dict[str, Any], own_frames: dict, pred_frames: dict, held: dict | None) -> tuple | None:
    """The own frame and the predecessor's frames a hybrid-MPC step used, from its diagnostics.

    Recordings before ``lead_frames``: the newest only.  None when a frame is missing.
    """
    if d.get("status") == "no_observation":
        return [], []
    if not all(isinstance(d.get(k), (int, float)) for k in ("own_t", "lead_t")):
        return None  # not a hybrid MPC's diagnostics (a foreign node's): nothing to rebuild from
    own = own_frames.get(round(d["own_t"], 9))
    lead = pred_frames.get(round(d["lead_t"], 9))
    if d.get("status") == "stale":
        return ([own], [lead]) if own is not None and lead is not None else None
    times = d.get("lead_frames", [d["lead_t"]])
    used = held.get(d["tick"], []) if held is not None else [pred_frames.get(round(tf, 9)) for tf in times]
    frames = [f for f in used if f is not None]
    if own is None or lead is None or not used or len(frames) < len(used):
        return None
    return [own], frames


def _recompute(
    rec: Recording, cfg: Config, me: str, rewindow: bool, res: ReplayResult, tolerance: float
) -> None:
    """Recompute ``me``'s commands and compare them with the recorded ones (into ``res``).

    Each tick, its :class:`~platoon.io.follower.Follower` holds the frames the controller held
    (rebuilt from the recording), the plans the radio had delivered to it by then and the chain
    in force, and builds the observation the node built.
    """
    follower = Follower(cfg, me)
    pred = follower.pred
    own_frames, pred_frames = _frames(rec, me), _frames(rec, pred)
    cmds = {m["tick"]: m for m in rec.topic(f"cmd/{me}")}
    mpc = cfg.for_robot(me).controller.kind == "hybrid_mpc"
    if mpc:
        # The full search, whatever the run had.  Unless asked to re-window, the MPC averages
        # every frame its diagnostics say it used (the run's window already chose them).
        same = (
            cfg
            if rewindow
            else dataclasses.replace(cfg, mpc=dataclasses.replace(cfg.mpc, lead_window=math.inf))
        )
        ctrl = build_controller(same, me, time_budget=0.0)
    else:
        ctrl = build_controller(cfg, me)
    fresh: dict[str, dict[int, int]] = {me: {}, pred: {}}
    held = held_frames(rec, cfg, pred, fresh[pred]) if rewindow or not mpc else None
    held_own = held_frames(rec, cfg, me, fresh[me]) if not mpc else {}
    # The frames of the robots it guarded against beside its predecessor: with avoid = "all" only.
    guarding = mpc and cfg.for_robot(me).mpc.avoid == "all"
    chains = recorded_chains(rec) if cfg.events else []
    everyone = {r: _frames(rec, r) for r in rec.robots("cmd") if r != me} if guarding or cfg.events else {}
    readies = sorted(
        (m for m in rec.topic("radio/ready") if isinstance(m.get("tick"), int) and not m.get("final")),
        key=lambda m: m["tick"],
    )
    _, field_size = cfg.layout()
    res.compared[me] = 0
    res.max_error[me] = 0.0
    for d in sorted(rec.topic(f"mpc/{me}/diagnostics"), key=lambda m: m["tick"]):
        tick, t = d["tick"], d["t"]
        chain = _chain_at(chains, tick)
        pred, extra = follower.situation(tick, chain)
        if cfg.events:
            pred_frames = everyone.get(pred, own_frames)
        others: dict[str, dict] | None = {}
        if mpc:
            got = (
                _role_frames(d, own_frames)
                if "role" in extra
                else _mpc_frames(d, own_frames, pred_frames, held)
            )
            others = _guarded(d, everyone)
            if got is None or others is None:
                res.missing_frames += 1
                continue
            counts = (len(got[0]), len(got[1]))
        else:  # any other controller: the frames it held, rebuilt as ``camera/ready`` counts them
            got = (held_own.get(tick, []), (held or {}).get(tick, []))
            counts = (fresh[me].get(tick, 0), fresh[pred].get(tick, 0))
        buffers = {me: FrameBuffer(field_size).hold(got[0], counts[0])}
        if pred != me:  # (a robot out of the chain, in a maneuver, has itself for predecessor)
            buffers[pred] = FrameBuffer(field_size).hold(got[1], counts[1])
        for r, f in (others or {}).items():  # avoid = "all": the frame of each it guarded against
            buffers[r] = FrameBuffer(field_size).hold([f], 1)
        follower.frames = buffers
        while follower.plans is not None and readies and readies[0]["tick"] <= tick:
            take_plans({me: follower.plans}, readies.pop(0))
        omega = ctrl.decide(follower.observe(t, tick, chain)).omega
        cmd = cmds.get(tick)
        if cmd is None:
            continue
        rec_w = (float(cmd["omega_l"]), float(cmd["omega_r"]))
        new_w = (float(omega[0]), float(omega[1]))
        follower.sent.append((t, *rec_w))
        _compare(res, me, tick, t, rec_w, new_w, d, ctrl, tolerance)


def _compare(res, me, tick, t, rec_w, new_w, d, ctrl, tolerance) -> None:
    """One replayed command against the recorded one (into ``res``)."""
    err = max(abs(a - b) for a, b in zip(rec_w, new_w))
    differs = err > tolerance or not all(math.isfinite(v) for v in new_w)
    if d.get("optimal") is False:
        # The run's time budget ran out at this tick: the full search may well differ.
        # The controller goes on from what the run sent, as the run's did.
        if differs:
            res.suboptimal.append(Mismatch(me, tick, t, rec_w, new_w))
            record = getattr(ctrl, "record_command", None)
            if callable(record):
                record(t, np.array(rec_w))
        return
    res.compared[me] += 1
    res.max_error[me] = max(res.max_error[me], err)
    if differs:
        res.mismatches.append(Mismatch(me, tick, t, rec_w, new_w))


def _user_code(kind: str, source: Any, res: ReplayResult) -> None:
    """A user's controller as recorded: importable, else loaded from its recorded file; its hash.

    ``source`` is the recording's (``nodes``: path, sha256).  A module not importable here is
    loaded from the recorded path, if it is there (a note says so); a module whose sha256 is
    not the recorded one gets a note before the comparison (its commands may differ).
    """
    if not isinstance(source, dict) or not source.get("path"):
        return
    path = str(source["path"])
    try:
        resolve(kind)
    except ConfigError:
        if not Path(path).is_file():
            raise ConfigError(
                f"controller.kind {kind!r}: not importable here, and {path} (recorded) is gone"
            ) from None
        load_from(kind, path)
        _note(res, f"{kind}: not importable here; loaded from the recorded {path}")
    now, then = source_of(kind).get("sha256"), source.get("sha256")
    if now and then and now != then:
        where = source_of(kind).get("path", path)
        said = f"sha256 {now[:12]}, recorded {then[:12]}"
        _note(
            res,
            f"{kind}: the code differs from the recording's ({where}: {said}); its commands may not match",
        )


def _policy_file(path: str, source: Any, res: ReplayResult) -> None:
    """A trained policy's file: a note before the comparison when it is not the recorded one."""
    then = source.get("sha256") if isinstance(source, dict) else None
    now = policy_source(path).get("sha256")
    if then and now and now != then:
        _note(
            res,
            f"policy {path}: the file differs from the recording's (sha256 {now[:12]}, recorded {then[:12]})",
        )


def _note(res: ReplayResult, line: str) -> None:
    if line not in res.notes:
        res.notes.append(line)


def replay(rec: Recording, overrides: list[str] | None = None, tolerance: float = 0.0) -> ReplayResult:
    """Recompute every follower's commands from the recorded frames and compare.

    A follower whose controller the replay cannot build here (a node not platoon's own, by the
    recording's ``nodes`` provenance) is skipped and named in ``ReplayResult.skipped``.
    """
    cfg = recorded_config(rec, overrides)
    # Another averaging window takes other frames: rebuild what each controller held.
    rewindow = cfg.mpc.lead_window != recorded_config(rec).mpc.lead_window
    res = ReplayResult()
    nodes = rec.nodes
    for me in rec.robots("mpc"):
        own_kind = cfg.for_robot(me).controller.kind
        kind = nodes.get(me, {}).get("kind", own_kind)
        if kind == "external":
            res.skipped[me] = "its controller was not platoon's own (an external node)"
            continue
        if kind == "ros2":
            res.skipped[me] = 'driven from ROS 2 (controller.kind = "ros2"): its commands came from outside'
            continue
        if kind == "policy":
            _policy_file(cfg.for_robot(me).controller.policy, nodes.get(me, {}).get("source"), res)
        else:
            _user_code(kind, nodes.get(me, {}).get("source"), res)
        _recompute(
            rec,
            cfg if kind == own_kind else cfg.replace(f"robots.{me}.controller.kind", kind),
            me,
            rewindow,
            res,
            tolerance,
        )
    return res
