"""Figures of a recorded run (matplotlib, Agg): the paper's Figs. 6-11 and a few more.

Every figure of a report gives a robot the same colour (:func:`robot_styles`), keeps its legend
outside the data, fits its time axis to the run, draws an event only when it happened within the
run, and says so in the panel where there is nothing to show.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from platoon.io.recording import Recording  # noqa: E402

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


def write_figures(
    rec: Recording, out: Path, decel_start: float | None, stability: dict | None = None
) -> list[Path]:
    """Write the report's PNG figures into ``out``; returns their paths."""
    cfg = rec.config
    mpc = cfg.get("mpc", {})
    d_safe, w_min, w_max = (
        mpc.get("d_safe", 0.15),
        mpc.get("omega_min", -2 * math.pi),
        mpc.get("omega_max", 2 * math.pi),
    )
    Ts = mpc.get("Ts", 0.11)
    followers = rec.robots("mpc")
    names = ["leader"] + followers
    style = robot_styles(names)
    poses = {n: _series(rec.topic(f"world/{n}/pose"), "t", "x", "y") for n in names}
    t_end = max((float(p[0][-1]) for p in poses.values() if len(p[0])), default=0.0)
    paths: list[Path] = []

    def timeline(ax) -> None:
        ax.set_xlim(0.0, max(t_end, Ts))
        ax.set_xlabel("time [s]")
        if decel_start is not None and decel_start < t_end:  # only an event that happened in the run
            ax.axvline(decel_start, ls=":", c="k", lw=1, label="leader decelerates")

    def save(fig, name):
        p = out / name
        fig.tight_layout()
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)

    for f in followers:
        t, x, y = poses[f]
        diags = [d for d in rec.topic(f"mpc/{f}/diagnostics") if "reference" in d]
        td = np.array([d["t"] for d in diags])
        ref = np.array([d["reference"] for d in diags]) if diags else np.zeros((0, 3))
        fig, ax = plt.subplots(figsize=(8, 4))
        ax.plot(t, x, c="C0", label="x")
        ax.plot(t, y, c="C1", label="y")
        if len(ref):  # each reference in its state's colour
            ax.plot(td + Ts, ref[:, 0], "--", c="C0", label="x reference")
            ax.plot(td + Ts, ref[:, 1], "--", c="C1", label="y reference")
        timeline(ax)
        ax.set_ylabel("x, y [m]")
        ax.set_title(f"{f}: state (solid) and reference (dashed)")
        _legend_outside(ax)
        save(fig, f"{f}_state.png")

        tc, wl, wr = _series(rec.topic(f"cmd/{f}"), "t", "omega_l", "omega_r")
        fig, ax = plt.subplots(figsize=(8, 4))
        ax.step(tc, wl, where="post", c="C2", label="omega_L")
        ax.step(tc, wr, where="post", c="C3", label="omega_R")
        for i, b in enumerate((w_min, w_max)):
            ax.axhline(b, c="r", lw=0.8, ls="--", label="limits" if i == 0 else None)
        timeline(ax)
        ax.set_ylabel("wheel speed [rad/s]")
        ax.set_title(f"{f}: input")
        _legend_outside(ax)
        save(fig, f"{f}_input.png")

    fig, ax = plt.subplots(figsize=(7.5, 5))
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
    save(fig, "plane.png")

    fig, ax = plt.subplots(figsize=(8, 4))
    for a, b in zip(names, names[1:]):
        ta, xa, ya = poses[a]
        tb, xb, yb = poses[b]
        m = min(len(ta), len(tb))
        ax.plot(tb[:m], np.hypot(xb[:m] - xa[:m], yb[:m] - ya[:m]), label=f"{b} to {a}", **style[b], lw=1)
    ax.axhline(d_safe, c="r", ls="--", lw=1, label="d_safe")
    timeline(ax)
    ax.set_ylabel("gap [m]")
    ax.set_title("gap to the predecessor (ground truth)")
    _legend_outside(ax)
    save(fig, "gap.png")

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
    save(fig, "solve_time.png")

    if stability and stability.get("errors"):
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
        save(fig, "string_stability.png")
    return paths
