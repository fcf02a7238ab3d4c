"""``platoon bench`` and ``platoon bench-platoon``: the solver and the platoon benchmarks."""

from __future__ import annotations

import functools
import json
import os
import platform
from functools import partial
from pathlib import Path

import typer
from rich.progress import Progress

from platoon.commands.common import (
    app,
    check_folder,
    check_writable,
    completed,
    console,
    err,
    fail,
    print_tables,
)
from platoon.config import load_config
from platoon.errors import UsageError


@app.command()
def bench(
    horizons: str = typer.Option("1,2,3,4,5,6", help="Comma-separated horizons N."),
    cases: int = typer.Option(300, min=1, help="Random cases per horizon."),
    seed: int = typer.Option(0, min=0, help="Seed of the case generator."),
    repeats: int = typer.Option(5, min=1, help="Solves per case; its time is their median."),
    obstacles: int = typer.Option(
        4, min=0, max=16, help="Obstacles in reach of each case of the extra rows."
    ),
    obstacle_horizons: str = typer.Option(
        "2", help="Horizons of the extra rows with --obstacles in reach (empty: none)."
    ),
    json_out: Path | None = typer.Option(None, "--json", help="Also write the rows as JSON."),
) -> None:
    """Enumeration (ProxSuite) against the MIQP peers (CPLEX, DAQP), same cases, same run.

    Then the same with obstacles in reach of every case (mpc.avoid = "all"'s rows).
    """
    hs = _horizons("--horizons", horizons)
    if not hs:
        fail(f"--horizons: each horizon must be from 1 to 8, got {horizons!r}")
    ohs = _horizons("--obstacle-horizons", obstacle_horizons) if obstacles else []
    if json_out is not None:
        check_writable("--json", json_out)
    try:
        import platoon.solvers.cplex  # noqa: F401
        import platoon.solvers.daqp  # noqa: F401
        from platoon.studies.bench import bench_horizon
    except ImportError as exc:
        fail(str(exc))
    rows = []
    with Progress(console=console, transient=True) as prog:
        for h in hs:
            task = prog.add_task(f"N = {h}", total=cases)
            rows.append(bench_horizon(h, cases, seed, progress=partial(prog.advance, task), repeats=repeats))
        for h in ohs:
            task = prog.add_task(f"N = {h}, {obstacles} obstacles", total=cases)
            advance = partial(prog.advance, task)
            rows.append(bench_horizon(h, cases, seed, progress=advance, repeats=repeats, obstacles=obstacles))
    title = (
        f"solve time per step, {cases} cases per N ({platform.processor() or platform.machine()}, "
        f"{platform.python_implementation()} {platform.python_version()})"
    )
    columns = ["N", "enum med [ms]", "enum p99 [ms]", "CPLEX med [ms]", "vs CPLEX", "DAQP med [ms]",
               "DAQP+build [ms]", "vs DAQP", "QPs per step", "infeasible steps", "max dJ", "mismatch",
               "dishonest"]  # fmt: skip
    table_rows = [
        [
            f"{r.horizon} +{r.obstacles} obst." if r.obstacles else str(r.horizon),
            f"{r.enum_median_ms:.3f}",
            f"{r.enum_p99_ms:.3f}",
            f"{r.cplex_median_ms:.3f}",
            f"{r.ratio:.1f}x",
            f"{r.daqp_median_ms:.3f}",
            f"{r.daqp_build_solve_median_ms:.3f}",
            f"{r.daqp_ratio:.2f}x",
            f"{r.qps_per_step:.2f}",
            str(r.infeasible),
            f"{r.max_cost_diff:.1e}",
            str(r.feasibility_mismatches),
            str(r.dishonest),
        ]
        for r in rows
    ]
    print_tables(title, columns, table_rows)
    if json_out is not None:
        json_out.write_text(
            json.dumps([dict(vars(r), ratio=r.ratio, daqp_ratio=r.daqp_ratio) for r in rows], indent=2)
        )
    if any(r.feasibility_mismatches or r.max_cost_diff > 1e-6 or r.dishonest for r in rows):
        err.print(
            "a backend disagreed beyond its tolerance (see mismatch, max dJ, dishonest)", highlight=False
        )
        raise typer.Exit(1)


def _horizons(flag: str, text: str) -> list[int]:
    """Comma-separated horizons from 1 to 8 (one line, exit 2, otherwise)."""
    try:
        hs = [int(h) for h in text.split(",") if h.strip()]
    except ValueError:
        fail(f"{flag}: expected comma-separated integers, got {text!r}")
    if any(h < 1 or h > 8 for h in hs):
        fail(f"{flag}: each horizon must be from 1 to 8, got {text!r}")
    return hs


@app.command("bench-platoon")
def bench_platoon(
    ks: str = typer.Option("1,5,10,20", "--ks", help="Comma-separated chain lengths K."),
    duration: float = typer.Option(60.0, min=1.0, help="Sim time of each lockstep run [s]."),
    realtime_duration: float = typer.Option(
        60.0, min=0.0, help="Sim time of each realtime run [s] (0: none)."
    ),
    groupings: str = typer.Option(
        "1,auto",
        help="Controllers per process to compare: integers or 'auto' (one controller process per core).",
    ),
    out_dir: Path = typer.Option(Path("recordings/bench"), "--out", help="Where the runs' MCAP files go."),
    json_out: Path | None = typer.Option(None, "--json", help="Also write the figures as JSON."),
    quick: bool = typer.Option(
        False,
        "--quick",
        help="K = 1, 10, 20, 60 s lockstep, defaults: the processes engine against the local engine.",
    ),
    overrides: list[str] = typer.Option(
        [],
        "--set",
        help="Override a config key of every run: section.key=value (e.g. run.fork_server=false).",
    ),
) -> None:
    """Whole platoons of K followers: speed in lockstep, deadline misses and latency in realtime.

    Each lockstep run's running phase (first tick to the world's done) is set against the same
    run on the one-process engine (``platoon run --engine local``: the same nodes, the same
    bytes), run here too: the ratio is the cost of the processes and Zenoh.
    """
    from platoon.studies.bench_platoon import auto_grouping, in_process_running, measure_run

    if quick:
        ks, duration, realtime_duration, groupings = "1,10,20", 60.0, 0.0, "auto"

    try:
        k_list = [int(k) for k in ks.split(",") if k.strip()]
        if not k_list or any(k < 1 or k > 64 for k in k_list):
            raise ValueError
    except ValueError:
        fail(f"--ks: expected comma-separated integers from 1 to 64, got {ks!r}")
    modes = [g.strip() for g in groupings.split(",") if g.strip()]
    if not modes or any(g != "auto" and not (g.isdigit() and int(g) >= 1) for g in modes):
        fail(f"--groupings: expected integers >= 1 or 'auto', got {groupings!r}")
    check_folder("--out", out_dir)
    try:
        load_config(None, overrides)
    except UsageError as exc:
        fail(f"--set: {exc}")
    if json_out is not None:
        check_writable("--json", json_out)
    out_dir.mkdir(parents=True, exist_ok=True)
    figures = []
    clocks = [("lockstep", duration)] + ([("realtime", realtime_duration)] if realtime_duration > 0 else [])
    with Progress(console=console, transient=True) as prog:
        for k in k_list:
            per_list = sorted({auto_grouping(k) if g == "auto" else min(int(g), k) for g in modes})
            for per in per_list:
                for clock, dur in clocks:
                    task = prog.add_task(f"K={k} {clock} {per}/process", total=dur)
                    fig = measure_run(
                        k,
                        clock,
                        dur,
                        per,
                        out_dir / f"k{k}_{clock}_{per}.mcap",
                        extra=overrides,
                        progress=functools.partial(completed, prog, task),
                    )
                    prog.remove_task(task)
                    if clock == "lockstep":
                        local = out_dir / f"k{k}_local.json"
                        fig.in_process_running_s, fig.in_process_total_s = in_process_running(
                            k, dur, local, overrides
                        )
                    figures.append(fig)
                    if not fig.ok:
                        err.print(f"[red]K={k} {clock} {per}/process: the run failed[/]")
    _print_platoon_tables(figures)
    if json_out is not None:
        json_out.write_text(json.dumps([f.as_dict() for f in figures], indent=2))
    if not all(f.ok for f in figures):
        raise typer.Exit(1)


def _print_platoon_tables(figures: list) -> None:
    """The platoon benchmark's tables: one row per run, then CPU per tick by kind of process."""
    title = (
        f"platoon benchmark ({platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"{platform.python_implementation()} {platform.python_version()})"
    )
    columns = ["K", "clock", "ctrl/proc", "first tick [s]", "running [s]", "total [s]", "sim-s / wall-s",
               "misses", "missed ticks in stalls", "longest stall [ms]", "latency med [ms]",
               "latency p99 [ms]", "round trip p99 [ms]", "CPU [s] (top nodes)", "peak [MiB]",
               "min gap [m]", "local engine [s]", "local total [s]", "ratio", "msgs / tick"]  # fmt: skip
    table_rows = []
    for f in figures:
        top = sorted(f.nodes.items(), key=lambda kv: -kv[1][0])
        cpu = ", ".join(f"{name} {c:.1f}" for name, (c, _) in top[:3])
        peak = max((m for _, (_, m) in f.nodes.items() if m == m), default=float("nan"))
        table_rows.append(
            [
                str(f.followers),
                f.clock,
                str(f.controllers_per_process),
                f"{f.first_tick_s:.2f}",
                f"{f.running_s:.2f}",
                f"{f.total_s:.2f}",
                f"{f.speed:.1f}",
                str(f.deadline_misses),
                f"{f.missed_ticks_in_stalls}/{f.missed_ticks}" if f.clock == "realtime" else "",
                f"{f.probe_max_stall_ms:.0f}" if f.clock == "realtime" else "",
                f"{f.latency_ms_median:.2f}",
                f"{f.latency_ms_p99:.2f}",
                f"{f.round_trip_ms_p99:.1f}",
                cpu,
                f"{peak:.0f}",
                f"{f.min_gap_m:.4f}",
                f"{f.in_process_running_s:.2f}",
                f"{f.in_process_total_s:.2f}",
                f"{f.ratio:.1f}",
                f"{f.messages_per_tick:.1f}",
            ]
        )
    print_tables(title, columns, table_rows, keys=3)
    kinds = sorted({kind for f in figures for kind in f.cpu_ms_per_tick()})
    cpu_rows = [
        [str(f.followers), f.clock, str(f.controllers_per_process)]
        + [f"{f.cpu_ms_per_tick().get(kind, float('nan')):.1f}" for kind in kinds]
        for f in figures
    ]
    cpu_title = "CPU [ms] per tick, by kind of process (controllers summed)"
    print_tables(cpu_title, ["K", "clock", "ctrl/proc", *kinds], cpu_rows, keys=3)
