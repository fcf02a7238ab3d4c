"""Metrics of a recorded run, computed from its ground truth, commands and diagnostics."""

from __future__ import annotations

import json
import math
import os
import statistics
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import msgspec
import numpy as np

from platoon.io.recording import Recording
from platoon.problem.chain import predecessor
from platoon.problem.obstacles import clearance, obstacles_from

__all__ = [
    "follower_metrics",
    "common_metrics",
    "yardstick",
    "string_stability",
    "summary",
    "write_summary",
    "read_summary",
    "ground_truth_safety",
    "path_deviation",
    "FOLLOWER_METRICS",
    "COMMON_METRICS",
]

#: The figures every follower is judged by alike, whatever its controller declares
#: (:func:`common_metrics`): the run's spacing policy, the leader's path, smoothness, spread.
COMMON_METRICS = (
    "common_spacing_error_rms_m",
    "common_spacing_error_peak_m",
    "common_tracking_error_rms_m",
    "common_gap_std_m",
    "common_path_rms_m",
    "common_domega_rms",
    "common_domega_max",
    "common_wheel_accel_rms",
)

#: The figures measured against each controller's own declared d_des (not comparable across kinds).
OWN_D_DES = ("rms_tracking_error_m", "spacing_error_rms_m", "spacing_error_peak_m")

#: The keys of each follower's figures in :func:`follower_metrics` and :func:`summary` (and
#: metrics.json).  ``rms_tracking_error_m`` and ``spacing_error_*`` are measured against the
#: controller's own declared ``d_des``; the ``common_*`` ones against one yardstick for all.
FOLLOWER_METRICS = (
    "rms_tracking_error_m",
    "min_gap_m",
    "final_gap_m",
    "max_abs_omega",
    "max_abs_domega",
    "infeasible_steps",
    "stale_steps",
    "held_back_steps",
    "suboptimal_steps",
    "unobserved_steps",
    "omega_overshoot",
    "gap_overshoot_m",
    "solve_ms_median",
    "solve_ms_p99",
    "margin_m",
    "fallback_share",
    "spacing_error_rms_m",
    "spacing_error_peak_m",
    "collisions",
    "saturated_commands",
    *COMMON_METRICS,
)


class _Pose(msgspec.Struct):
    """The numbers of a pose message that a :class:`Track` keeps (its other fields skipped)."""

    t: float
    x: float
    y: float
    theta: float


_POSES = msgspec.json.Decoder(list[_Pose])


@dataclass(frozen=True)
class Track:
    """One robot's ground truth: sim times ``t`` [s] (rounded to 1 us, sorted, unique), ``pose`` (n, 3)."""

    t: np.ndarray
    pose: np.ndarray

    @classmethod
    def of(cls, msgs: list[dict[str, Any]]) -> Track:
        """From ``pose`` messages in any order; of two at one time, the later one."""
        if not msgs:
            return cls(np.zeros(0), np.zeros((0, 3)))
        t = np.array([m["t"] for m in msgs], dtype=float)
        return cls.of_arrays(t, np.array([(m["x"], m["y"], m["theta"]) for m in msgs], dtype=float))

    @classmethod
    def of_topic(cls, rec: Recording, suffix: str) -> Track:
        """``of(rec.topic(suffix))``, read straight from the payloads when each is a plain pose.

        A run's poses are: msgspec reads their numbers into :class:`_Pose` without making a dict
        of each (a chain's ground truth is most of a run's messages); anything else (a NaN, a
        missing field, a topic already decoded) goes the way of :meth:`of`.
        """
        name = rec.find(suffix)
        if name is None or rec.messages.decoded(name):
            return cls.of(rec.topic(suffix))
        raw = rec.messages.raw(name)
        try:
            poses = _POSES.decode(b"[" + b",".join([data for _, data in raw]) + b"]")
        except (msgspec.DecodeError, msgspec.ValidationError):
            return cls.of(rec.topic(suffix))
        if len(poses) != len(raw):  # (a payload that was not one JSON value)
            return cls.of(rec.topic(suffix))
        if not poses:
            return cls(np.zeros(0), np.zeros((0, 3)))
        t = np.array([p.t for p in poses], dtype=float)
        return cls.of_arrays(t, np.array([(p.x, p.y, p.theta) for p in poses], dtype=float))

    @classmethod
    def of_arrays(cls, t: np.ndarray, pose: np.ndarray) -> Track:
        """From times [s] and poses (n, 3) in any order; of two at one time, the later one."""
        t = np.round(t, 6)
        order = np.argsort(t, kind="stable")[::-1]  # the latest of equal times first
        t_u, first = np.unique(t[order], return_index=True)
        return cls(t_u, pose[order][first])

    def at(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(whether there is a pose at each of ``times``, the poses there: nan where none)."""
        out = np.full((len(times), 3), np.nan)
        if not len(self.t):
            return np.zeros(len(times), dtype=bool), out
        i = np.minimum(np.searchsorted(self.t, times), len(self.t) - 1)
        found = self.t[i] == times
        out[found] = self.pose[i[found]]
        return found, out


#: The order of a follower's figures (as they always came; FOLLOWER_METRICS lists them by topic).
_ORDER = (
    *FOLLOWER_METRICS[: FOLLOWER_METRICS.index("fallback_share")],
    *FOLLOWER_METRICS[FOLLOWER_METRICS.index("fallback_share") + 1 :],
    "fallback_share",
)

#: Ground truth of a chain: robot -> its :class:`Track`.
Truth = dict[str, Track]


def _by_tick(msgs: list[dict[str, Any]]) -> dict[int, dict[str, Any]]:
    return {m["tick"]: m for m in msgs if "tick" in m}


def _d_des_in_force(diags: dict[int, dict[str, Any]], Ts: float, default: float):
    """d_des [m] at any times (an array): that of the latest tick at or before each (the command in force).

    Recordings from before the spacing policy carry no ``d_des``: ``default`` (d_safe + eps).
    """
    ticks = sorted(t for t, d in diags.items() if d.get("d_des") is not None)
    times = np.array([t * Ts for t in ticks])
    values = np.array([diags[t]["d_des"] for t in ticks], dtype=float)

    def at(t: np.ndarray) -> np.ndarray:
        if not len(values):
            return np.full(len(t), default)
        i = np.searchsorted(times, np.asarray(t) + 1e-9, side="right") - 1
        return values[np.maximum(i, 0)]

    return at


def predecessor_in_force(rec: Recording, robot: str):
    """``times -> whom robot follows at each`` (None: out of the chain then), from the recorded ``topology``.

    A run without maneuvers records none: its predecessor by name, always.
    """
    chains = sorted((m["t"], m["chain"]) for m in rec.topic("topology") if isinstance(m.get("chain"), list))
    if not chains:
        fixed = predecessor(robot)
        return lambda t: np.full(len(t), fixed, dtype=object)
    times = np.array([t for t, _ in chains])
    ahead = np.array([c[c.index(robot) - 1] if robot in c[1:] else None for _, c in chains], dtype=object)

    def at(t: np.ndarray) -> np.ndarray:
        i = np.searchsorted(times, np.asarray(t) + 1e-9, side="right") - 1
        return ahead[np.maximum(i, 0)]

    return at


def _ahead(truth: Truth, pred_at, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(found, pose) of the predecessor in force at each of ``times`` (not found: none then, or no pose)."""
    found = np.zeros(len(times), dtype=bool)
    out = np.full((len(times), 3), np.nan)
    whom = pred_at(times)
    for name in {w for w in whom if w is not None}:
        mine = whom == name
        got, poses = truth[name].at(times[mine]) if name in truth else (np.zeros(int(mine.sum()), bool), None)
        idx = np.flatnonzero(mine)[got]
        found[idx] = True
        out[idx] = poses[got] if poses is not None else np.nan
    return found, out


def _chain_truth(rec: Recording, names: list[str]) -> Truth:
    return {n: Track.of_topic(rec, f"world/{n}/pose") for n in names}


def follower_metrics(
    rec: Recording,
    d_safe: float,
    eps: float,
    Ts: float,
    decel_start: float | None = None,
    *,
    truth: Truth | None = None,
) -> dict[str, dict[str, float]]:
    """Per follower: RMS tracking error, minimum gap, wheel speeds, infeasible steps, solve times.

    ``rms_tracking_error_m`` is the RMS over control ticks of the ground-truth distance from the
    follower to the reference point p_e built from its predecessor's ground truth at that tick.
    """
    names = rec.robots("cmd")
    truth = truth if truth is not None else _chain_truth(rec, names)
    timing = rec.topic("timing/world")
    # The world's count of each robot's commands clipped to the wheel limit, as of its last tick.
    saturated = timing[-1].get("saturated", {}) if timing else {}
    saturated = saturated if isinstance(saturated, dict) else {}
    events = [e for e in rec.topic("world/events") if e.get("kind") == "collision"]
    out: dict[str, dict[str, float]] = {}
    for n in (m for m in names if m != "leader"):
        pred_at = predecessor_in_force(rec, n)
        cmds = _by_tick(rec.topic(f"cmd/{n}"))
        diags = _by_tick(rec.topic(f"mpc/{n}/diagnostics"))
        d_des = _d_des_in_force(diags, Ts, d_safe + eps)
        out[n] = {
            **_gaps_and_errors(truth, n, pred_at, cmds, d_des, Ts, d_safe + eps, decel_start),
            **_from_diagnostics(diags),
            "collisions": sum(1 for e in events if n in e.get("robots", [])),
            "saturated_commands": int(saturated.get(n, 0)),
        }
        out[n].update(_radio(diags))
    return {n: {k: out[n][k] for k in _ORDER if k in out[n]} for n in out}


def _gaps_and_errors(
    truth: Truth,
    n: str,
    pred_at,
    cmds: dict[int, dict[str, Any]],
    d_des,
    Ts: float,
    target: float,
    decel_start: float | None,
) -> dict[str, float]:
    """A follower's figures from its ground truth and its commands (see :func:`follower_metrics`)."""
    own = truth.get(n, Track.of([]))
    found, lead = _ahead(truth, pred_at, own.t)
    gap_t, gaps = own.t[found], np.hypot(*(own.pose[found, :2] - lead[found, :2]).T)
    late = gap_t >= 2.0 - 1e-9  # after the start-up transient, as string_stability
    spacing = gaps[late] - d_des(gap_t[late])
    ticks = np.array(sorted(cmds), dtype=int)
    om = np.array([[cmds[k]["omega_l"], cmds[k]["omega_r"]] for k in ticks]).reshape(-1, 2)
    t_cmd = np.array([cmds[k]["t"] for k in ticks], dtype=float)
    t_tick = np.round(ticks * Ts, 6)
    errs = _tracking(own, truth, pred_at, t_tick, d_des)
    omega_over, gap_over = 0.0, 0.0
    if decel_start is not None and len(om):
        after = t_cmd >= decel_start
        settle = om[t_cmd >= t_cmd[-1] - 1.0].mean(axis=0)  # the last second
        if after.any():
            omega_over = float(max(0.0, (settle - om[after].min(axis=0)).max()))
        g_after = gaps[gap_t >= decel_start]
        if len(g_after):
            gap_over = float(max(0.0, target - g_after.min()))
    nan = float("nan")
    return {
        "rms_tracking_error_m": float(np.sqrt(np.mean(np.square(errs)))) if len(errs) else nan,
        "min_gap_m": float(gaps.min()) if len(gaps) else nan,
        "final_gap_m": float(gaps[-1]) if len(gaps) else nan,
        "max_abs_omega": float(np.abs(om).max()) if len(om) else 0.0,
        "max_abs_domega": float(np.abs(np.diff(om, axis=0)).max()) if len(om) > 1 else 0.0,
        "omega_overshoot": omega_over,
        "gap_overshoot_m": gap_over,
        "spacing_error_rms_m": float(np.sqrt(np.mean(spacing * spacing))) if len(spacing) else nan,
        "spacing_error_peak_m": float(np.abs(spacing).max()) if len(spacing) else nan,
    }


def _median_p99(name: str, values: list[float]) -> dict[str, float]:
    """``<name>_median`` and ``<name>_p99`` of ``values`` (nan if none), by the standard library.

    numpy's median and percentile import numpy.ma the first time they run, which a one-off
    summary pays in full; these are the same median and the linear (inclusive) percentile.
    """
    if not values:
        return {f"{name}_median": math.nan, f"{name}_p99": math.nan}
    p99 = statistics.quantiles(values, n=100, method="inclusive")[-1] if len(values) > 1 else values[0]
    return {f"{name}_median": float(statistics.median(values)), f"{name}_p99": float(p99)}


def _from_diagnostics(diags: dict[int, dict[str, Any]]) -> dict[str, float]:
    """A follower's counts of kinds of steps and its solve times, from its diagnostics."""
    solve = [float(d["solve_ms"]) for d in diags.values()]
    margins = [d["margin"] for d in diags.values() if d.get("margin") is not None]
    status = [d.get("status") for d in diags.values()]
    return {
        "infeasible_steps": sum(
            1 for d in diags.values() if not d.get("feasible", False) and "status" not in d
        ),
        "stale_steps": status.count("stale"),
        "held_back_steps": sum(1 for d in diags.values() if d.get("held_back")),
        "suboptimal_steps": sum(1 for d in diags.values() if d.get("optimal") is False),
        "unobserved_steps": status.count("no_observation"),
        **_median_p99("solve_ms", solve),
        "margin_m": float(margins[-1]) if margins else 0.0,
    }


def _radio(diags: dict[int, dict[str, Any]]) -> dict[str, float]:
    """A follower that heard someone over the radio (issue 27): the share of its ticks without a plan."""
    heard = [bool(d["fallback"]) for d in diags.values() if "fallback" in d]
    return {"fallback_share": sum(heard) / len(heard)} if heard else {}


def string_stability(
    rec: Recording,
    d_safe: float,
    eps: float,
    from_t: float = 2.0,
    *,
    truth: Truth | None = None,
    Ts: float = 0.11,
) -> dict[str, Any]:
    """Spacing errors along the chain and how they grow from one follower to the next.

    The spacing error of follower k is e_k(t) = |p_k - p_(k-1)| - d_des,k(t) from the ground
    truth (every substep), d_des the run's spacing policy's desired distance of the command in
    force (d_safe + eps in recordings from before the policy), for t >= ``from_t`` [s] (after
    the start-up transient, where every follower closes the same initial gap).  Peak is
    max |e_k|, RMS the root mean square; the ratios ||e_k|| / ||e_(k-1)|| are given from f2
    on.  A chain is string stable in this run when every ratio stays at or below 1.
    """
    names = rec.robots("cmd")
    truth = truth if truth is not None else _chain_truth(rec, names)
    errors: dict[str, dict[str, float]] = {}
    for a, b in zip(names, names[1:]):
        d_des = _d_des_in_force(_by_tick(rec.topic(f"mpc/{b}/diagnostics")), Ts, d_safe + eps)
        back = truth[b]
        late = back.t >= from_t - 1e-9
        found, ahead = truth[a].at(back.t[late])
        pose, t = back.pose[late][found], back.t[late][found]
        e = np.hypot(*(pose[:, :2] - ahead[found, :2]).T) - d_des(t)
        if len(e):
            errors[b] = {"peak_m": float(np.abs(e).max()), "rms_m": float(np.sqrt(np.mean(e * e)))}
    peak_ratio, rms_ratio = {}, {}
    followers = list(errors)
    for prev, cur in zip(followers, followers[1:]):
        p0, r0 = errors[prev]["peak_m"], errors[prev]["rms_m"]
        peak_ratio[cur] = errors[cur]["peak_m"] / p0 if p0 > 0 else float("nan")
        rms_ratio[cur] = errors[cur]["rms_m"] / r0 if r0 > 0 else float("nan")
    return {
        "from_t": from_t,
        "errors": errors,
        "peak_ratio": peak_ratio,
        "rms_ratio": rms_ratio,
        "max_peak_ratio": max(peak_ratio.values(), default=float("nan")),
        "max_rms_ratio": max(rms_ratio.values(), default=float("nan")),
    }


def yardstick(rec: Recording) -> dict[str, tuple[float, float]]:
    """Per follower, the run's spacing policy: (d_safe + margin + eps [m], headway [s]).

    The common desired distance is ``base + headway * v``, v the follower's true speed: what the
    run's config asks of every follower, not what its controller declares.  The margin is the
    config's (``Config.margin()``, per robot); a recorded config that no longer loads gives
    none (0 m).
    """
    from platoon.config import config_from_dict
    from platoon.errors import ConfigError

    raw, names = rec.config, [n for n in rec.robots("cmd") if n != "leader"]
    plat, mpc = raw.get("platoon", {}), raw.get("mpc", {})
    headway = float(plat.get("headway", 0.0)) if plat.get("spacing") == "time_gap" else 0.0
    try:
        cfg = config_from_dict(raw, "the recorded config")
    except (ConfigError, ValueError, TypeError, KeyError):
        base = float(mpc.get("d_safe", 0.15)) + float(mpc.get("eps", 0.006))
        return {n: (base, headway) for n in names}
    out = {}
    for n in names:
        mine = cfg.for_robot(n)
        out[n] = (mine.mpc.d_safe + mine.margin() + mine.mpc.eps, headway)
    return out


def common_metrics(
    rec: Recording, truth: Truth, Ts: float, path: dict[str, float] | None = None
) -> dict[str, dict[str, float]]:
    """Per follower, the :data:`COMMON_METRICS`: one yardstick for every controller.

    Spacing and tracking against the run's spacing policy (:func:`yardstick`, v from ground
    truth), the gap's spread (std of the ground-truth gap to the predecessor in force), the RMS
    distance from the leader's path (:func:`path_deviation`), and the wheel commands'
    smoothness: RMS and max change per step [rad/s], RMS wheel acceleration [rad/s^2].  Gaps and
    spreads from t >= 2 s on (after the start-up transient, as :func:`string_stability`).
    """
    path = path if path is not None else path_deviation(rec, truth)
    nan = float("nan")
    out: dict[str, dict[str, float]] = {}
    for n, (base, headway) in yardstick(rec).items():
        own = truth.get(n, Track.of([]))
        pred_at = predecessor_in_force(rec, n)
        found, lead = _ahead(truth, pred_at, own.t)
        v = _speed(own)
        gap_t, gaps = own.t[found], np.hypot(*(own.pose[found, :2] - lead[found, :2]).T)
        late = gap_t >= 2.0 - 1e-9
        spacing = gaps[late] - (base + headway * v[found][late])
        cmds = _by_tick(rec.topic(f"cmd/{n}"))
        om = np.array([[c["omega_l"], c["omega_r"]] for _, c in sorted(cmds.items())]).reshape(-1, 2)
        dom = np.diff(om, axis=0)
        t_tick = np.round(np.array(sorted(cmds), dtype=float) * Ts, 6)
        errs = _tracking(own, truth, pred_at, t_tick, partial(_policy, base, headway, own.t, v))
        out[n] = {
            "common_spacing_error_rms_m": float(np.sqrt(np.mean(spacing**2))) if len(spacing) else nan,
            "common_spacing_error_peak_m": float(np.abs(spacing).max()) if len(spacing) else nan,
            "common_tracking_error_rms_m": float(np.sqrt(np.mean(errs**2))) if len(errs) else nan,
            "common_gap_std_m": float(np.std(gaps[late])) if late.any() else nan,
            "common_path_rms_m": float(path.get(n, nan)),
            "common_domega_rms": float(np.sqrt(np.mean(dom**2))) if len(dom) else 0.0,
            "common_domega_max": float(np.abs(dom).max()) if len(dom) else 0.0,
            "common_wheel_accel_rms": float(np.sqrt(np.mean((dom / Ts) ** 2))) if len(dom) else 0.0,
        }
    return out


def _policy(base: float, headway: float, t_true: np.ndarray, v: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The run's desired distance [m] at times ``t``: ``base + headway * v``, v the true speed."""
    return base + headway * (np.interp(t, t_true, v) if len(t_true) else np.zeros(len(t)))


def _speed(track: Track) -> np.ndarray:
    """A robot's true forward speed [m/s] at each of its samples, never below 0 (as d_des takes it)."""
    if len(track.t) < 2:
        return np.zeros(len(track.t))
    vx, vy = (np.gradient(track.pose[:, i], track.t) for i in (0, 1))
    th = track.pose[:, 2]
    return np.maximum(0.0, vx * np.cos(th) + vy * np.sin(th))


def _tracking(own: Track, truth: Truth, pred_at, t_tick: np.ndarray, d_at) -> np.ndarray:
    """The distance [m] at each tick from a follower to the point ``d_at(t)`` behind its predecessor."""
    here, me = own.at(t_tick)
    there, ahead = _ahead(truth, pred_at, t_tick)
    both = here & there
    d = ahead[both, :2] - me[both, :2]
    dist = np.hypot(d[:, 0], d[:, 1])
    heading = np.column_stack([np.cos(me[both, 2]), np.sin(me[both, 2])])
    e = np.where((dist > 1e-9)[:, None], d / np.where(dist > 1e-9, dist, 1.0)[:, None], heading)
    pe = ahead[both, :2] - np.asarray(d_at(t_tick[both]))[:, None] * e
    return np.hypot(*(me[both, :2] - pe).T)


def leader_events(rec: Recording) -> list[dict[str, Any]]:
    """The leader path's events (``{"t", "name"}``) as the recording holds them.

    Recordings before the ``leader`` record ran a shipped profile: its events by its name.
    """
    raw = rec.metadata.get("leader", {}).get("events")
    if raw is not None:
        return list(json.loads(raw))
    from platoon.problem.leader import PROFILES

    prof = PROFILES.get(rec.config.get("leader", {}).get("profile", ""))
    return [{"t": t, "name": name} for t, name in prof.events] if prof is not None else []


def summary(rec: Recording) -> dict[str, Any]:
    """Metrics with the run's own d_safe, eps and Ts (from the recorded config)."""
    cfg = rec.config
    mpc = cfg.get("mpc", {})
    decel = next((e["t"] for e in leader_events(rec) if e["name"] == "decel_start"), None)
    truth = _chain_truth(rec, rec.robots("cmd"))  # every world pose, decoded once for both
    d_safe, eps = mpc.get("d_safe", 0.15), mpc.get("eps", 0.006)
    Ts = mpc.get("Ts", 0.11)
    followers = follower_metrics(rec, d_safe, eps, Ts, decel, truth=truth)
    path = path_deviation(rec, truth)
    common = common_metrics(rec, truth, Ts, path)
    return {
        "followers": {n: {**m, **common.get(n, {})} for n, m in followers.items()},
        "string_stability": string_stability(rec, d_safe, eps, truth=truth, Ts=Ts),
        "yardstick": {n: {"base_m": b, "headway_s": h} for n, (b, h) in yardstick(rec).items()},
        # Which figures are measured against what (the report's and the tables' "own"/"common").
        "measured_against": {"own_d_des": list(OWN_D_DES), "common": list(COMMON_METRICS)},
        "ground_truth": {**ground_truth_safety(rec, truth), "path_rms_m": path},
        "run": rec.run,
        "truncated": rec.truncated,
        "decel_start": decel,
        "leader": {
            "profile": rec.metadata.get("leader", {}).get("profile", cfg.get("leader", {}).get("profile")),
            "events": leader_events(rec),
        },
    }


def write_summary(rec: Recording, path: Path) -> bool:
    """:func:`summary` of ``rec`` into ``path`` as JSON, if JSON gives it back exactly; whether it did.

    Written whole or not at all (a reader never sees half of it).  What JSON would change (a
    tuple, a key that is not a string) is not written: its reader computes the summary instead.
    """
    full = summary(rec)
    text = json.dumps(full)
    if repr(json.loads(text)) != repr(full):
        return False
    part = path.with_name(path.name + ".part")
    part.write_text(text)
    os.replace(part, path)
    return True


def read_summary(path: Path) -> dict[str, Any] | None:
    """What :func:`write_summary` wrote in ``path`` (None: no such file, or not one of those)."""
    try:
        out = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return out if isinstance(out, dict) and isinstance(out.get("followers"), dict) else None


def ground_truth_safety(rec: Recording, truth: Truth | None = None) -> dict[str, Any]:
    """Closest approach in ground truth: of any two robots, and of any robot to any obstacle.

    ``min_robot_distance_m`` is centre to centre (to set against d_safe), with the pair and
    the time; ``min_obstacle_clearance_m`` is the gap between a robot's body (its
    ``world.robot_radius``) and an obstacle (< 0: they overlap), None without obstacles.
    """
    cfg = rec.config
    names = rec.robots("cmd")
    truth = truth if truth is not None else _chain_truth(rec, names)
    empty = Track.of([])
    series = {n: (truth.get(n, empty).t, truth.get(n, empty).pose[:, :2]) for n in names}
    out: dict[str, Any] = {"min_robot_distance_m": None, "closest_robots": None}
    best = math.inf
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            (ta, pa), (tb, pb) = series[a], series[b]
            common, ia, ib = np.intersect1d(ta, tb, return_indices=True)
            if not len(common):
                continue
            d = np.hypot(*(pa[ia] - pb[ib]).T)
            k = int(np.argmin(d))
            if d[k] < best:
                best = float(d[k])
                out.update(min_robot_distance_m=best, closest_robots=[a, b, float(common[k])])
    obstacles = obstacles_from(cfg.get("world", {}).get("obstacles", []), "world.obstacles", "the recording")
    out.update(min_obstacle_clearance_m=None, closest_obstacle=None)
    radius = cfg.get("world", {}).get("robot_radius", 0.035)
    best = math.inf
    for n in names:
        t, p = series[n]
        if not len(t):
            continue
        own = cfg.get("robots", {}).get(n, {}).get("world", {}).get("robot_radius", radius)
        for j, ob in enumerate(obstacles):
            c = clearance(ob, p[:, 0], p[:, 1]) - own
            k = int(np.argmin(c))
            if c[k] < best:
                best = float(c[k])
                out.update(min_obstacle_clearance_m=best, closest_obstacle=[n, f"obstacle{j}", float(t[k])])
    return out


#: Followers start in a line behind the leader's start, off its path: the path's RMS is taken
#: from this sim time [s] on.
PATH_FROM = 5.0


def path_deviation(rec: Recording, truth: Truth | None = None, from_t: float = PATH_FROM) -> dict[str, float]:
    """Per follower, the RMS distance [m] of its true position from the leader's driven path.

    The path is the leader's ground-truth positions (every physics substep, a few mm apart),
    after the line of the robots' start positions (sampled 1 mm apart, the way the followers
    came); each follower sample from ``from_t`` [s] on counts its distance to the nearest of them.
    """
    names = rec.robots("cmd")
    truth = truth if truth is not None else _chain_truth(rec, names)
    lead = truth["leader"].pose[:, :2] if "leader" in truth else np.zeros((0, 2))
    starts = [truth[n].pose[0, :2] for n in reversed(names) if n in truth and len(truth[n].t)]
    line = [
        a + (b - a) * s
        for a, b in zip(starts, starts[1:])
        for s in np.linspace(0.0, 1.0, max(2, int(np.hypot(*(b - a)) / 1e-3)), endpoint=False)
    ]
    if line:
        lead = np.vstack([np.array(line), lead])
    followers = [n for n in names[1:] if n in truth]
    pts = [truth[n].pose[truth[n].t >= from_t, :2] for n in followers]
    if not len(lead) or not sum(len(p) for p in pts):
        return {}
    # Every follower at once (a bound across two followers' samples is still a bound).
    best = np.split(nearest(np.vstack(pts), lead), np.cumsum([len(p) for p in pts])[:-1])
    return {n: float(np.sqrt(np.mean(b**2))) for n, b in zip(followers, best) if len(b)}


def nearest(pts: np.ndarray, path: np.ndarray, every: int = 32) -> np.ndarray:
    """The distance [m] of each of ``pts`` (P, 2) to the nearest of ``path``'s points (L, 2), exactly.

    ``pts`` is a trajectory: every ``every``-th point's distance is measured to every path point;
    for the points between, the two measured neighbours bound it from above (the triangle
    inequality), and only path points within that bound in x can be nearer: only those are
    measured.
    """
    anchors = pts[::every]
    exact = _nearest_all(anchors, path)
    k = np.arange(len(pts)) // every
    bound = exact[k] + np.hypot(*(pts - anchors[k]).T)
    k1 = np.minimum(k + 1, len(anchors) - 1)
    bound = np.minimum(bound, exact[k1] + np.hypot(*(pts - anchors[k1]).T))
    bound = bound * (1 + 1e-6) + 1e-9  # rounding never leaves the nearest point outside
    order = np.argsort(path[:, 0], kind="stable")
    px, py = path[order, 0], path[order, 1]
    lo = np.searchsorted(px, pts[:, 0] - bound, side="left")
    hi = np.searchsorted(px, pts[:, 0] + bound, side="right")
    lens = np.maximum(hi - lo, 1)
    starts = np.cumsum(lens) - lens
    idx = np.minimum(np.repeat(lo - starts, lens) + np.arange(int(lens.sum())), len(px) - 1)
    owner = np.repeat(np.arange(len(pts)), lens)
    return np.minimum.reduceat(np.hypot(px[idx] - pts[owner, 0], py[idx] - pts[owner, 1]), starts)


def _nearest_all(pts: np.ndarray, path: np.ndarray) -> np.ndarray:
    """The distance [m] of each of ``pts`` to the nearest of every point of ``path``, by brute force."""
    best = np.full(len(pts), np.inf)
    for i in range(0, len(path), 1024):  # in blocks: a 60 s run has thousands of each
        block = path[i : i + 1024]
        dx = pts[:, None, 0] - block[None, :, 0]
        dy = pts[:, None, 1] - block[None, :, 1]
        best = np.minimum(best, (dx * dx + dy * dy).min(axis=1))
    return np.sqrt(best)
