"""Metrics of a recorded run, computed from its ground truth, commands and diagnostics."""

from __future__ import annotations

import bisect
import json
import math
from typing import Any

import numpy as np

from platoon.io.recording import Recording
from platoon.problem.chain import predecessor
from platoon.problem.obstacles import clearance, obstacles_from

__all__ = [
    "follower_metrics",
    "string_stability",
    "summary",
    "ground_truth_safety",
    "path_deviation",
    "FOLLOWER_METRICS",
]

#: The keys of each follower's figures in :func:`follower_metrics` (and metrics.json).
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
)


#: Ground truth of a chain: robot -> sim time t [s] (rounded to 1 us) -> pose (x, y, theta).
Truth = dict[str, dict[float, np.ndarray]]


def _by_tick(msgs: list[dict[str, Any]]) -> dict[int, dict[str, Any]]:
    return {m["tick"]: m for m in msgs if "tick" in m}


def _truth_at(msgs: list[dict[str, Any]]) -> dict[float, np.ndarray]:
    return {round(m["t"], 6): np.array([m["x"], m["y"], m["theta"]]) for m in msgs}


def _d_des_in_force(diags: dict[int, dict[str, Any]], Ts: float, default: float):
    """d_des [m] at any time: that of the latest tick at or before it (the command in force).

    Recordings from before the spacing policy carry no ``d_des``: ``default`` (d_safe + eps).
    """
    ticks = sorted(t for t, d in diags.items() if d.get("d_des") is not None)
    times = np.array([t * Ts for t in ticks])
    values = np.array([diags[t]["d_des"] for t in ticks])

    def at(t: float) -> float:
        i = int(np.searchsorted(times, t + 1e-9, side="right")) - 1
        return float(values[max(i, 0)]) if len(values) else default

    return at


def predecessor_in_force(rec: Recording, robot: str):
    """``t -> whom robot follows at t`` (None: out of the chain then), from the recorded ``topology``.

    A run without maneuvers records none: its predecessor by name, always.
    """
    chains = sorted((m["t"], m["chain"]) for m in rec.topic("topology") if isinstance(m.get("chain"), list))
    if not chains:
        fixed = predecessor(robot)
        return lambda t: fixed
    times = [t for t, _ in chains]
    ahead = [c[c.index(robot) - 1] if robot in c and c.index(robot) > 0 else None for _, c in chains]

    def at(t: float) -> str | None:
        i = bisect.bisect_right(times, t + 1e-9) - 1
        return ahead[max(i, 0)]

    return at


def _ahead(truth: Truth, pred_at):
    """``t -> the true pose of the predecessor in force at t`` (None: none then, or no pose)."""
    return lambda t: truth.get(pred_at(t) or "", {}).get(t)


def _chain_truth(rec: Recording, names: list[str]) -> Truth:
    return {n: _truth_at(rec.topic(f"world/{n}/pose")) for n in names}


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
    out: dict[str, dict[str, float]] = {}
    for n in names:
        if n == "leader":
            continue
        ahead_at = _ahead(truth, predecessor_in_force(rec, n))
        cmds = _by_tick(rec.topic(f"cmd/{n}"))
        diags = _by_tick(rec.topic(f"mpc/{n}/diagnostics"))
        d_des = _d_des_in_force(diags, Ts, d_safe + eps)
        gaps, errs, spacing = [], [], []
        for t, pose in truth[n].items():
            lead = ahead_at(t)
            if lead is not None:
                gaps.append(float(np.hypot(*(pose[:2] - lead[:2]))))
                if t >= 2.0 - 1e-9:  # after the start-up transient, as string_stability
                    spacing.append(gaps[-1] - d_des(t))
        for tick in sorted(cmds):
            t = round(tick * Ts, 6)
            own, ahead = truth[n].get(t), ahead_at(t)
            if own is None or ahead is None:
                continue
            d = ahead[:2] - own[:2]
            dist = float(np.hypot(*d))
            e = d / dist if dist > 1e-9 else np.array([math.cos(own[2]), math.sin(own[2])])
            pe = ahead[:2] - d_des(t) * e
            errs.append(float(np.hypot(*(own[:2] - pe))))
        om = (
            np.array([[c["omega_l"], c["omega_r"]] for _, c in sorted(cmds.items())])
            if cmds
            else np.zeros((0, 2))
        )
        t_cmd = np.array([c["t"] for _, c in sorted(cmds.items())]) if cmds else np.zeros(0)
        gap_t = np.array([t for t in truth[n] if ahead_at(t) is not None])
        omega_over, gap_over = 0.0, 0.0
        if decel_start is not None and len(om):
            after = t_cmd >= decel_start
            settle = om[t_cmd >= t_cmd[-1] - 1.0].mean(axis=0)  # the last second
            if after.any():
                omega_over = float(max(0.0, (settle - om[after].min(axis=0)).max()))
            g_after = np.array(gaps)[gap_t >= decel_start] if len(gaps) else np.zeros(0)
            if len(g_after):
                gap_over = float(max(0.0, d_safe + eps - g_after.min()))
        solve = np.array([d["solve_ms"] for d in diags.values()]) if diags else np.zeros(0)
        margins = [d["margin"] for d in diags.values() if d.get("margin") is not None]
        sp = np.array(spacing)
        out[n] = {
            "rms_tracking_error_m": float(np.sqrt(np.mean(np.square(errs)))) if errs else float("nan"),
            "min_gap_m": min(gaps) if gaps else float("nan"),
            "final_gap_m": gaps[-1] if gaps else float("nan"),
            "max_abs_omega": float(np.abs(om).max()) if len(om) else 0.0,
            "max_abs_domega": float(np.abs(np.diff(om, axis=0)).max()) if len(om) > 1 else 0.0,
            "infeasible_steps": int(
                sum(1 for d in diags.values() if not d.get("feasible", False) and "status" not in d)
            ),
            "stale_steps": int(sum(1 for d in diags.values() if d.get("status") == "stale")),
            "held_back_steps": int(sum(1 for d in diags.values() if d.get("held_back"))),
            "suboptimal_steps": int(sum(1 for d in diags.values() if d.get("optimal") is False)),
            "unobserved_steps": int(sum(1 for d in diags.values() if d.get("status") == "no_observation")),
            "omega_overshoot": omega_over,
            "gap_overshoot_m": gap_over,
            "solve_ms_median": float(np.median(solve)) if len(solve) else float("nan"),
            "solve_ms_p99": float(np.percentile(solve, 99)) if len(solve) else float("nan"),
            "margin_m": float(margins[-1]) if margins else 0.0,
            "spacing_error_rms_m": float(np.sqrt(np.mean(sp * sp))) if len(sp) else float("nan"),
            "spacing_error_peak_m": float(np.abs(sp).max()) if len(sp) else float("nan"),
            "collisions": int(
                sum(
                    1
                    for e in rec.topic("world/events")
                    if e.get("kind") == "collision" and n in e.get("robots", [])
                )
            ),
            "saturated_commands": int(saturated.get(n, 0)) if isinstance(saturated, dict) else 0,
        }
        out[n].update(_radio(diags))
    return out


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
        e = np.array(
            [
                np.hypot(*(pose[:2] - truth[a][t][:2])) - d_des(t)
                for t, pose in truth[b].items()
                if t >= from_t - 1e-9 and t in truth[a]
            ]
        )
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
    return {
        "followers": follower_metrics(rec, d_safe, eps, mpc.get("Ts", 0.11), decel, truth=truth),
        "string_stability": string_stability(rec, d_safe, eps, truth=truth, Ts=mpc.get("Ts", 0.11)),
        "ground_truth": {**ground_truth_safety(rec, truth), "path_rms_m": path_deviation(rec, truth)},
        "run": rec.run,
        "truncated": rec.truncated,
        "decel_start": decel,
        "leader": {
            "profile": rec.metadata.get("leader", {}).get("profile", cfg.get("leader", {}).get("profile")),
            "events": leader_events(rec),
        },
    }


def ground_truth_safety(rec: Recording, truth: Truth | None = None) -> dict[str, Any]:
    """Closest approach in ground truth: of any two robots, and of any robot to any obstacle.

    ``min_robot_distance_m`` is centre to centre (to set against d_safe), with the pair and
    the time; ``min_obstacle_clearance_m`` is the gap between a robot's body (its
    ``world.robot_radius``) and an obstacle (< 0: they overlap), None without obstacles.
    """
    cfg = rec.config
    names = rec.robots("cmd")
    truth = truth if truth is not None else _chain_truth(rec, names)
    series = {}
    for n in names:
        times = sorted(truth.get(n, {}))
        series[n] = (np.array(times), np.array([truth[n][t][:2] for t in times]).reshape(-1, 2))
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
    lead = np.array([truth["leader"][t][:2] for t in sorted(truth.get("leader", {}))]).reshape(-1, 2)
    starts = [truth[n][min(truth[n])][:2] for n in reversed(names) if truth.get(n)]
    line = [
        a + (b - a) * s
        for a, b in zip(starts, starts[1:])
        for s in np.linspace(0.0, 1.0, max(2, int(np.hypot(*(b - a)) / 1e-3)), endpoint=False)
    ]
    if line:
        lead = np.vstack([np.array(line), lead])
    out: dict[str, float] = {}
    for n in names[1:]:
        pts = np.array([truth[n][t][:2] for t in sorted(truth.get(n, {})) if t >= from_t]).reshape(-1, 2)
        if not len(pts) or not len(lead):
            continue
        best = np.full(len(pts), np.inf)
        for i in range(0, len(lead), 512):  # in blocks: a 60 s run has thousands of each
            block = lead[i : i + 512]
            d = np.hypot(pts[:, None, 0] - block[None, :, 0], pts[:, None, 1] - block[None, :, 1])
            best = np.minimum(best, d.min(axis=1))
        out[n] = float(np.sqrt(np.mean(best**2)))
    return out
