"""Figures of a recorded run (matplotlib, Agg): the paper's Figs. 6-11 and a few more.

Every figure of a report gives a robot the same colour (:func:`robot_styles`), keeps its legend
outside the data, fits its time axis to the run, draws an event only when it happened within the
run, and says so in the panel where there is nothing to show.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.axes import Axes  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.patches import Circle, Polygon  # noqa: E402

from platoon.io.recording import Recording  # noqa: E402
from platoon.problem.obstacles import Obstacle  # noqa: E402

__all__ = ["write_figures", "robot_styles"]

_DASHES = ["-", "--", "-.", ":"]


def robot_styles(names: list[str]) -> dict[str, dict[str, Any]]:
    """A colour (and, past the palette, a line style) per robot: the leader black, followers apart.

    Up to 10 followers take tab10's colours, up to 20 tab20's; longer chains repeat tab20 with
    another line style each round, so no two robots look alike.
    """
    followers = [n for n in names if n != "leader"]
    palette = plt.get_cmap("tab10" if len(followers) <= 10 else "tab20").colors  # type: ignore[attr-defined]
    styles: dict[str, dict[str, Any]] = {"leader": {"color": "black", "ls": "-"}}
    for i, name in enumerate(followers):
        styles[name] = {"color": palette[i % len(palette)], "ls": _DASHES[(i // len(palette)) % len(_DASHES)]}
    return styles


def _series(msgs, *keys):
    return [np.array([m[k] for m in msgs]) for k in keys]


def _legend_outside(ax, **kwargs) -> None:
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0, **kwargs)


def _nothing(ax, why: str) -> None:
    ax.text(0.5, 0.5, why, ha="center", va="center", transform=ax.transAxes, fontsize=9, color="0.4")
    ax.set_xticks([])
    ax.set_yticks([])


@dataclass
class _Sheet:
    """Where the figures go and what every time axis shares: the run's end and the leader's deceleration."""

    out: Path
    t_end: float
    Ts: float
    decel_start: float | None
    paths: list[Path] = field(default_factory=list)
    #: the scenario's faults as injected (``control/fault``): (t [s], "hang of controller-f2")
    faults: list[tuple[float, str]] = field(default_factory=list)

    def timeline(self, ax: Axes) -> None:
        """A time axis over the run, the leader's deceleration and each fault marked where they happened."""
        ax.set_xlim(0.0, max(self.t_end, self.Ts))
        ax.set_xlabel("time [s]")
        if self.decel_start is not None and self.decel_start < self.t_end:
            ax.axvline(self.decel_start, ls=":", c="k", lw=1, label="leader decelerates")
        for t, what in self.faults:
            ax.axvline(t, ls="-.", c="tab:red", lw=1, label=f"fault: {what}")

    def save(self, fig: Figure, name: str) -> None:
        """Write ``fig`` as ``out/name`` and close it."""
        p = self.out / name
        fig.tight_layout()
        fig.savefig(p, dpi=110)
        plt.close(fig)
        self.paths.append(p)


def wheel_limits(config: dict, robot: str) -> tuple[float, float]:
    """``robot``'s controller's wheel limits [rad/s] in a recorded config: its own, else the run's."""
    mpc = config.get("mpc", {})
    own = config.get("robots", {}).get(robot, {}).get("mpc", {})
    lo, hi = mpc.get("omega_min", -2 * math.pi), mpc.get("omega_max", 2 * math.pi)
    return float(own.get("omega_min", lo)), float(own.get("omega_max", hi))


def write_figures(
    rec: Recording, out: Path, decel_start: float | None, stability: dict | None = None
) -> list[Path]:
    """Write the report's PNG figures into ``out``; returns their paths."""
    mpc = rec.config.get("mpc", {})
    followers = rec.robots("mpc")
    names = ["leader"] + followers
    style = robot_styles(names)
    poses = {n: _series(rec.topic(f"world/{n}/pose"), "t", "x", "y") for n in names}
    t_end = max((float(p[0][-1]) for p in poses.values() if len(p[0])), default=0.0)
    faults = [(float(m["t"]), f"{m['fault']} of {m['node']}") for m in rec.topic("control/fault")]
    sheet = _Sheet(out, t_end, mpc.get("Ts", 0.11), decel_start, faults=faults)
    for f in followers:
        _state_figure(sheet, rec, f, poses[f])
        _input_figure(sheet, rec, f, wheel_limits(rec.config, f))
    _plane_figure(sheet, names, poses, style, rec.config.get("world", {}).get("obstacles", []))
    _gap_figure(sheet, names, poses, style, mpc.get("d_safe", 0.15))
    _solve_time_figure(sheet, rec, followers, style)
    if any("plan_age" in d for f in followers for d in rec.topic(f"mpc/{f}/diagnostics")):
        _plan_figure(sheet, rec, followers, style)
    if stability and stability.get("errors"):
        _string_stability_figure(sheet, stability)
    return sheet.paths


def _plan_figure(sheet: _Sheet, rec: Recording, followers: list[str], style: dict) -> None:
    """Radio runs: each follower's plan age over time, and the ticks it fell back (no fresh plan)."""
    fig, (age, back) = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True)
    for f in followers:
        diags = [d for d in rec.topic(f"mpc/{f}/diagnostics") if "plan_age" in d or "fallback" in d]
        t = np.array([d["t"] for d in diags])
        ages = np.array([np.nan if d.get("plan_age") is None else d["plan_age"] for d in diags])
        fell = np.array([bool(d.get("fallback")) for d in diags])
        age.plot(t, ages, label=f, **style[f])
        k = followers.index(f)
        back.plot(t[fell], np.full(fell.sum(), k), "|", ms=8, c=style[f]["color"])
    age.set_ylabel("plan age [s]")
    age.set_title("plans over the radio: age of the plan held, and the ticks without a fresh one")
    back.set_yticks(range(len(followers)), followers)
    back.set_ylabel("fell back")
    sheet.timeline(age)
    sheet.timeline(back)
    _legend_outside(age)
    sheet.save(fig, "plans.png")


def _state_figure(sheet: _Sheet, rec: Recording, f: str, pose: tuple) -> None:
    """X and y of follower ``f`` against its reference q_e(k+1|t), each in its state's colour."""
    t, x, y = pose
    diags = [d for d in rec.topic(f"mpc/{f}/diagnostics") if "reference" in d]
    td = np.array([d["t"] for d in diags])
    ref = np.array([d["reference"] for d in diags]) if diags else np.zeros((0, 3))
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.plot(t, x, c="C0", label="x")
    ax.plot(t, y, c="C1", label="y")
    if len(ref):
        ax.plot(td + sheet.Ts, ref[:, 0], "--", c="C0", label="x reference")
        ax.plot(td + sheet.Ts, ref[:, 1], "--", c="C1", label="y reference")
    sheet.timeline(ax)
    ax.set_ylabel("x, y [m]")
    ax.set_title(f"{f}: state (solid) and reference (dashed)")
    _legend_outside(ax)
    sheet.save(fig, f"{f}_state.png")


def _input_figure(sheet: _Sheet, rec: Recording, f: str, limits: tuple[float, float]) -> None:
    """Follower ``f``'s wheel speeds as commanded, with the limits of Eq. 12."""
    tc, wl, wr = _series(rec.topic(f"cmd/{f}"), "t", "omega_l", "omega_r")
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.step(tc, wl, where="post", c="C2", label="omega_L")
    ax.step(tc, wr, where="post", c="C3", label="omega_R")
    for i, b in enumerate(limits):
        ax.axhline(b, c="r", lw=0.8, ls="--", label="limits" if i == 0 else None)
    sheet.timeline(ax)
    ax.set_ylabel("wheel speed [rad/s]")
    ax.set_title(f"{f}: input")
    _legend_outside(ax)
    sheet.save(fig, f"{f}_input.png")


def _plane_figure(sheet: _Sheet, names: list[str], poses: dict, style: dict, obstacles: list) -> None:
    """Every robot's path in the plane, start and end marked; the obstacles in grey."""
    fig, ax = plt.subplots(figsize=(7.5, 5))
    for o in obstacles:
        if "radius" in o:
            ax.add_patch(Circle((o["x"], o["y"]), o["radius"], color="0.6", zorder=0))
        else:
            box = Obstacle(o["x"], o["y"], w=o["w"], h=o["h"], theta=o.get("theta", 0.0))
            ax.add_patch(Polygon(box.corners(), closed=True, color="0.6", zorder=0))
    for n in names:
        _, x, y = poses[n]
        ax.plot(x, y, label=n, color=style[n]["color"], ls=style[n]["ls"], lw=1.2)
        if len(x):
            ax.plot(x[0], y[0], "s", ms=3, color=style[n]["color"])
            ax.plot(x[-1], y[-1], "o", ms=5, color=style[n]["color"])
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title("paths (square: start, dot: end)")
    _legend_outside(ax)
    sheet.save(fig, "plane.png")


def _gap_figure(sheet: _Sheet, names: list[str], poses: dict, style: dict, d_safe: float) -> None:
    """Each follower's ground-truth gap to its predecessor, with d_safe."""
    fig, ax = plt.subplots(figsize=(8, 4))
    for a, b in zip(names, names[1:]):
        ta, xa, ya = poses[a]
        tb, xb, yb = poses[b]
        m = min(len(ta), len(tb))
        ax.plot(tb[:m], np.hypot(xb[:m] - xa[:m], yb[:m] - ya[:m]), label=f"{b} to {a}", **style[b], lw=1)
    ax.axhline(d_safe, c="r", ls="--", lw=1, label="d_safe")
    sheet.timeline(ax)
    ax.set_ylabel("gap [m]")
    ax.set_title("gap to the predecessor (ground truth)")
    _legend_outside(ax)
    sheet.save(fig, "gap.png")


def _solve_time_figure(sheet: _Sheet, rec: Recording, followers: list[str], style: dict) -> None:
    """The distribution of each follower's controller step time."""
    fig, ax = plt.subplots(figsize=(8, 4))
    data = [[d["solve_ms"] for d in rec.topic(f"mpc/{f}/diagnostics")] for f in followers]
    shown = [(f, ms) for f, ms in zip(followers, data) if ms]
    if shown:
        box = ax.boxplot([ms for _, ms in shown], whis=(1, 99), showfliers=True, patch_artist=True)
        for patch, (f, _) in zip(box["boxes"], shown):
            patch.set_facecolor(style[f]["color"])
            patch.set_alpha(0.6)
        ax.set_xticks(range(1, len(shown) + 1), [f for f, _ in shown])
        ax.set_ylabel("controller step [ms]")
        ax.set_title("time per controller step (box: quartiles, whiskers: 1st-99th percentile)")
    else:
        _nothing(ax, "no controller step was recorded")
    sheet.save(fig, "solve_time.png")


def _string_stability_figure(sheet: _Sheet, stability: dict) -> None:
    """Spacing errors along the chain, and their amplification from each follower to the next."""
    errs = stability["errors"]
    ks = [int(n[1:]) for n in errs]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.8))
    ax1.plot(ks, [e["peak_m"] * 1e3 for e in errs.values()], "o-", c="C0", label="peak |e_k|")
    ax1.plot(ks, [e["rms_m"] * 1e3 for e in errs.values()], "s-", c="C1", label="RMS e_k")
    ax1.set_xlabel("follower k")
    ax1.set_ylabel("spacing error [mm]")
    ax1.set_title(f"spacing error (t >= {stability['from_t']:g} s)")
    ax1.set_xticks(ks)
    ax1.legend(fontsize=8)
    ax2.set_title("amplification along the chain")
    if stability["peak_ratio"]:
        kr = [int(n[1:]) for n in stability["peak_ratio"]]
        ax2.plot(kr, list(stability["peak_ratio"].values()), "o-", c="C0", label="peak ratio")
        ax2.plot(kr, list(stability["rms_ratio"].values()), "s-", c="C1", label="RMS ratio")
        ax2.axhline(1.0, c="k", ls=":", lw=1)
        ax2.set_xlabel("follower k")
        ax2.set_ylabel("||e_k|| / ||e_(k-1)||")
        ax2.set_xticks(kr)
        ax2.legend(fontsize=8)
    else:
        _nothing(ax2, "one follower: no ratio along a chain\n(it takes two or more)")
    sheet.save(fig, "string_stability.png")
