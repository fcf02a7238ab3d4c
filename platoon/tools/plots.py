"""Figures of a recorded run (matplotlib, Agg): the paper's Figs. 6-11 and a few more."""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from platoon.io.recording import Recording  # noqa: E402

__all__ = ["write_figures"]


def _series(msgs, *keys):
    return [np.array([m[k] for m in msgs]) for k in keys]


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
    followers = rec.robots("mpc")
    names = ["leader"] + followers
    paths: list[Path] = []

    def mark(ax):
        if decel_start is not None:
            ax.axvline(decel_start, ls=":", c="k", lw=1, label="leader decelerates")

    def save(fig, name):
        p = out / name
        fig.tight_layout()
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)

    for f in followers:
        truth = rec.topic(f"world/{f}/pose")
        t, x, y = _series(truth, "t", "x", "y")
        diags = [d for d in rec.topic(f"mpc/{f}/diagnostics") if "reference" in d]
        td = np.array([d["t"] for d in diags])
        ref = np.array([d["reference"] for d in diags]) if diags else np.zeros((0, 3))
        fig, ax = plt.subplots(figsize=(7, 4))
        ax.plot(t, x, label="x")
        ax.plot(t, y, label="y")
        if len(ref):
            ax.plot(td + mpc.get("Ts", 0.11), ref[:, 0], "--", label="x reference")
            ax.plot(td + mpc.get("Ts", 0.11), ref[:, 1], "--", label="y reference")
        mark(ax)
        ax.set_xlabel("time [s]")
        ax.set_ylabel("x, y [m]")
        ax.set_title(f"{f}: state (solid) and reference (dashed)")
        ax.legend(fontsize=8)
        save(fig, f"{f}_state.png")

        cmds = rec.topic(f"cmd/{f}")
        tc, wl, wr = _series(cmds, "t", "omega_l", "omega_r")
        fig, ax = plt.subplots(figsize=(7, 4))
        ax.step(tc, wl, where="post", label="omega_L")
        ax.step(tc, wr, where="post", label="omega_R")
        for b in (w_min, w_max):
            ax.axhline(b, c="r", lw=0.8, ls="--")
        mark(ax)
        ax.set_xlabel("time [s]")
        ax.set_ylabel("wheel speed [rad/s]")
        ax.set_title(f"{f}: input (bounds dashed)")
        ax.legend(fontsize=8)
        save(fig, f"{f}_input.png")

    fig, ax = plt.subplots(figsize=(6, 5))
    for n in names:
        _, x, y = _series(rec.topic(f"world/{n}/pose"), "t", "x", "y")
        ax.plot(x, y, label=n)
        if len(x):
            ax.plot(x[-1], y[-1], "o", ms=4)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title("paths")
    ax.legend(fontsize=8)
    save(fig, "plane.png")

    fig, ax = plt.subplots(figsize=(7, 4))
    for a, b in zip(names, names[1:]):
        ta, xa, ya = _series(rec.topic(f"world/{a}/pose"), "t", "x", "y")
        tb, xb, yb = _series(rec.topic(f"world/{b}/pose"), "t", "x", "y")
        m = min(len(ta), len(tb))
        ax.plot(tb[:m], np.hypot(xb[:m] - xa[:m], yb[:m] - ya[:m]), label=f"{b} to {a}")
    ax.axhline(d_safe, c="r", ls="--", lw=1, label="d_safe")
    mark(ax)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("gap [m]")
    ax.set_title("gap to the predecessor")
    ax.legend(fontsize=8)
    save(fig, "gap.png")

    fig, ax = plt.subplots(figsize=(7, 4))
    for f in followers:
        ms = [d["solve_ms"] for d in rec.topic(f"mpc/{f}/diagnostics")]
        if ms:
            ax.hist(ms, bins=40, histtype="step", label=f)
    ax.set_xlabel("controller step [ms]")
    ax.set_ylabel("ticks")
    ax.set_title("solve time per controller")
    ax.legend(fontsize=8)
    save(fig, "solve_time.png")

    if stability and stability.get("errors"):
        errs = stability["errors"]
        ks = [int(n[1:]) for n in errs]
        fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(9, 3.8))
        ax1.plot(ks, [e["peak_m"] * 1e3 for e in errs.values()], "o-", label="peak |e_k|")
        ax1.plot(ks, [e["rms_m"] * 1e3 for e in errs.values()], "s-", label="RMS e_k")
        ax1.set_xlabel("follower k")
        ax1.set_ylabel("spacing error [mm]")
        ax1.set_title(f"spacing error (t >= {stability['from_t']:g} s)")
        ax1.legend(fontsize=8)
        if stability["peak_ratio"]:
            kr = [int(n[1:]) for n in stability["peak_ratio"]]
            ax2.plot(kr, list(stability["peak_ratio"].values()), "o-", label="peak ratio")
            ax2.plot(kr, list(stability["rms_ratio"].values()), "s-", label="RMS ratio")
            ax2.axhline(1.0, c="k", ls=":", lw=1)
            ax2.legend(fontsize=8)
        ax2.set_xlabel("follower k")
        ax2.set_ylabel("||e_k|| / ||e_(k-1)||")
        ax2.set_title("amplification along the chain")
        for ax in (ax1, ax2):
            ax.set_xticks(ks)
        save(fig, "string_stability.png")
    return paths
