"""The ``platoon`` command line (typer).

Exit codes, for every command: 0 done, 1 a failure in the run, 2 bad usage, bad config or an
unreadable file (one clear line, never a traceback), 130 interrupted.
"""

from __future__ import annotations

import functools
import json
import os
import platform
import signal
import sys
from pathlib import Path
from typing import NoReturn

import numpy as np
import typer
from rich.console import Console
from rich.progress import Progress, TaskID
from rich.table import Table

from platoon.config import ConfigError, load_config

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="Two-wheeled robots in a platoon, steered by an exact hybrid MPC.",
)
console = Console()
err = Console(stderr=True)


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def _completed(prog: Progress, task: TaskID, t: float) -> None:
    prog.update(task, completed=t)


def _fail(message: str, code: int = 2) -> NoReturn:
    err.print(f"[bold red]error:[/] {message}", highlight=False)
    raise typer.Exit(code)


@app.command()
def demo(
    config: Path | None = typer.Argument(None, help="TOML config (default configs/paper.toml)."),
    followers: int | None = typer.Option(None, "--followers", "-k", help="Number of followers."),
    duration: float | None = typer.Option(None, help="Sim time [s]."),
    set_: list[str] = typer.Option([], "--set", help="Override a config key: section.key=value."),
) -> None:
    """Single-process closed loop: the paper's scenario with Eq. 4 as the plant."""
    from platoon.sim.loop import simulate

    try:
        cfg = load_config(config, set_)
    except ConfigError as exc:
        _fail(str(exc))
    res = simulate(cfg, followers, duration)
    p = cfg.mpc_params()
    gaps = res.gaps()
    table = Table(title=f"platoon demo: {cfg.leader.profile}, N={p.horizon}, {res.t[-1] + p.Ts:.1f} s")
    for col in (
        "robot",
        "min gap [m]",
        "final gap [m]",
        "target [m]",
        "max |omega|",
        "infeasible",
        "solve median [ms]",
        "solve p99 [ms]",
    ):
        table.add_column(col, justify="right")
    for k, name in enumerate(res.names[1:]):
        sm = res.solve_ms[:, k]
        table.add_row(
            name,
            f"{gaps[:, k].min():.4f}",
            f"{gaps[-1, k]:.4f}",
            f"{p.d_safe + p.eps:.4f}",
            f"{np.abs(res.omega[:, k + 1]).max():.3f}",
            str(int((~res.feasible[:, k]).sum())),
            f"{np.median(sm):.3f}",
            f"{np.percentile(sm, 99):.3f}",
        )
    console.print(table)
    closest = float(gaps.min())
    if closest >= p.d_safe:
        console.print("[green]never closer than d_safe[/]")
    elif closest >= p.d_safe - 0.005:
        console.print(
            f"[yellow]closest {closest:.4f} m: within 5 mm of d_safe (PWA model error, held predecessor)[/]"
        )
    else:
        console.print(f"[red]came {p.d_safe - closest:.4f} m closer than d_safe[/]")
        raise typer.Exit(1)


@app.command()
def bench(
    horizons: str = typer.Option("1,2,3,4", help="Comma-separated horizons N."),
    cases: int = typer.Option(300, min=1, help="Random cases per horizon."),
    seed: int = typer.Option(0, min=0, help="Seed of the case generator."),
    json_out: Path | None = typer.Option(None, "--json", help="Also write the rows as JSON."),
) -> None:
    """Enumeration (ProxSuite) against the paper's MIQP (CPLEX), same cases, same run."""
    try:
        hs = [int(h) for h in horizons.split(",") if h.strip()]
    except ValueError:
        _fail(f"--horizons: expected comma-separated integers, got {horizons!r}")
    if not hs or any(h < 1 or h > 8 for h in hs):
        _fail(f"--horizons: each horizon must be from 1 to 8, got {horizons!r}")
    try:
        import platoon.solvers.cplex  # noqa: F401
        from platoon.tools.bench import bench_horizon
    except ImportError as exc:
        _fail(str(exc))
    rows = []
    with Progress(console=console, transient=True) as prog:
        for h in hs:
            task = prog.add_task(f"N = {h}", total=cases)
            rows.append(bench_horizon(h, cases, seed, progress=lambda task=task: prog.advance(task)))
    table = Table(
        title=f"solve time per step, {cases} cases per N ({platform.processor() or platform.machine()}, "
        f"{platform.python_implementation()} {platform.python_version()})"
    )
    for col in (
        "N",
        "enum med ms",
        "enum p99 ms",
        "CPLEX med ms",
        "CPLEX p99 ms",
        "ratio",
        "QPs/step",
        "seqs/step",
        "infeas.",
        "max dJ",
        "mismatch",
    ):
        table.add_column(col, justify="right")
    for r in rows:
        table.add_row(
            str(r.horizon),
            f"{r.enum_median_ms:.3f}",
            f"{r.enum_p99_ms:.3f}",
            f"{r.cplex_median_ms:.3f}",
            f"{r.cplex_p99_ms:.3f}",
            f"{r.ratio:.1f}x",
            f"{r.qps_per_step:.2f}",
            f"{r.sequences_per_step:.1f}",
            str(r.infeasible),
            f"{r.max_cost_diff:.1e}",
            str(r.feasibility_mismatches),
        )
    Console(width=max(console.width, 120)).print(table)
    if json_out is not None:
        json_out.write_text(json.dumps([dict(vars(r), ratio=r.ratio) for r in rows], indent=2))
    if any(r.feasibility_mismatches or r.max_cost_diff > 1e-6 for r in rows):
        err.print("[red]the enumeration disagreed with CPLEX[/]")
        raise typer.Exit(1)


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
) -> None:
    """Whole platoons of K followers: speed in lockstep, deadline misses and latency in realtime."""
    from platoon.tools.bench_platoon import auto_grouping, measure_run

    try:
        k_list = [int(k) for k in ks.split(",") if k.strip()]
        if not k_list or any(k < 1 or k > 64 for k in k_list):
            raise ValueError
    except ValueError:
        _fail(f"--ks: expected comma-separated integers from 1 to 64, got {ks!r}")
    modes = [g.strip() for g in groupings.split(",") if g.strip()]
    if not modes or any(g != "auto" and not (g.isdigit() and int(g) >= 1) for g in modes):
        _fail(f"--groupings: expected integers >= 1 or 'auto', got {groupings!r}")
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
                        progress=functools.partial(_completed, prog, task),
                    )
                    prog.remove_task(task)
                    figures.append(fig)
                    if not fig.ok:
                        err.print(f"[red]K={k} {clock} {per}/process: the run failed[/]")
    table = Table(
        title=f"platoon benchmark ({platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"{platform.python_implementation()} {platform.python_version()})"
    )
    for col in (
        "K",
        "clock",
        "ctrl/proc",
        "first tick s",
        "running s",
        "total s",
        "sim-s/wall-s",
        "misses",
        "missed ticks in stalls",
        "longest stall ms",
        "latency med ms",
        "latency p99 ms",
        "round trip p99 ms",
        "CPU s (top nodes)",
        "peak MiB",
        "min gap",
    ):
        table.add_column(col, justify="right")
    for f in figures:
        top = sorted(f.nodes.items(), key=lambda kv: -kv[1][0])
        cpu = ", ".join(f"{name} {c:.1f}" for name, (c, _) in top[:3])
        peak = max((m for _, (_, m) in f.nodes.items() if m == m), default=float("nan"))
        table.add_row(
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
        )
    Console(width=max(console.width, 200)).print(table)
    if json_out is not None:
        json_out.write_text(json.dumps([f.as_dict() for f in figures], indent=2))
    if not all(f.ok for f in figures):
        raise typer.Exit(1)


@app.command()
def run(
    config: Path | None = typer.Argument(None, help="TOML config (default configs/paper.toml)."),
    followers: int | None = typer.Option(None, "--followers", "-k", help="Number of followers K."),
    horizon: int | None = typer.Option(None, "--horizon", "-N", help="MPC horizon N."),
    clock: str | None = typer.Option(None, "--clock", help="lockstep or realtime."),
    duration: float | None = typer.Option(None, "--duration", help="Sim time [s]."),
    seed: int | None = typer.Option(None, "--seed", help="Seed of every noise source."),
    record: Path | None = typer.Option(None, "--record", help="MCAP path (default recordings/<run>.mcap)."),
    set_: list[str] = typer.Option([], "--set", help="Override a config key: section.key=value."),
    listen: str | None = typer.Option(
        None, "--listen", help="Router endpoint (default a free loopback port)."
    ),
    external: list[str] = typer.Option([], "--external", help="A node started by hand (e.g. controller-f1)."),
    run_id: str | None = typer.Option(None, "--run-id", help="Run id (default: a new one)."),
    controllers_per_process: int | None = typer.Option(
        None,
        "--controllers-per-process",
        help="Followers' controllers per OS process (default 1; 0: one controller process per core).",
    ),
    verbose: bool = typer.Option(
        False, "--verbose", "-v", help="Log at DEBUG level (logs in recordings/<run>.logs/)."
    ),
) -> None:
    """Run the platoon as separate processes over Zenoh and record it to MCAP."""
    from platoon.io.recording import read_recording
    from platoon.tools.analysis import summary
    from platoon.tools.launcher import launch

    overrides = list(set_)
    for key, value in (
        ("platoon.followers", followers),
        ("mpc.horizon", horizon),
        ("sim.duration", duration),
        ("sim.seed", seed),
        ("run.controllers_per_process", controllers_per_process),
    ):
        if value is not None:
            overrides.append(f"{key}={value}")
    if clock is not None:
        overrides.append(f'run.clock="{clock}"')
    try:
        cfg = load_config(config, overrides)
    except ConfigError as exc:
        _fail(str(exc))
    if listen is not None and not listen.startswith("tcp/"):
        _fail(f"--listen: expected an endpoint like tcp/127.0.0.1:7447, got {listen!r}")
    # Ctrl-C and SIGTERM shut the run down, even if this process was started with them ignored
    # (a shell's background job, or a parent that ignores SIGINT, passes that on).
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, _interrupt)
    with Progress(console=console, transient=True) as prog:
        task = prog.add_task("sim time", total=cfg.sim.duration)
        res = launch(
            cfg,
            config,
            overrides,
            record=record,
            listen=listen,
            on_tick=lambda t: prog.update(task, completed=t),
            external=tuple(external),
            run_id=run_id,
            log_level="DEBUG" if verbose else "INFO",
        )
    if res.interrupted:
        err.print(f"interrupted: robots braked, nodes stopped, recording {res.recording} finished")
        raise typer.Exit(130)
    if res.done is None:
        bad = {n: c for n, c in res.returncodes.items() if c}
        err.print(
            f"[red]run {res.run} failed[/]: nodes exited {bad or res.returncodes}; "
            f"logs in {res.recording.parent / (res.recording.stem + '.logs')}"
        )
        raise typer.Exit(1)
    rec = read_recording(res.recording)
    metrics = summary(rec)["followers"]
    table = Table(
        title=f"run {res.run}: {cfg.platoon.followers} followers, N={cfg.mpc.horizon}, "
        f"{cfg.run.clock}, {cfg.sim.duration:g} s sim in {res.wall_time:.2f} s wall"
    )
    for col in (
        "robot",
        "RMS err [m]",
        "min gap [m]",
        "final gap [m]",
        "max |omega|",
        "infeasible",
        "solve med [ms]",
        "solve p99 [ms]",
    ):
        table.add_column(col, justify="right")
    for name, m in metrics.items():
        table.add_row(
            name,
            f"{m['rms_tracking_error_m']:.4f}",
            f"{m['min_gap_m']:.4f}",
            f"{m['final_gap_m']:.4f}",
            f"{m['max_abs_omega']:.3f}",
            str(m["infeasible_steps"]),
            f"{m['solve_ms_median']:.3f}",
            f"{m['solve_ms_p99']:.3f}",
        )
    console.print(table)
    extra = ""
    if cfg.run.clock == "realtime":
        extra = f", deadline misses: {res.done.get('deadline_misses', 0)}"
    console.print(f"recording: {res.recording} (collisions: {res.done.get('collisions', 0)}{extra})")
    if res.failed:
        err.print(
            f"[red]node {', '.join(res.failed)} died[/] ({res.done.get('reason')}); "
            f"logs in {res.recording.parent / (res.recording.stem + '.logs')}"
        )
    if not res.ok:
        raise typer.Exit(1)


@app.command()
def node(
    kind: str = typer.Argument(..., help="world, camera, controller, leader or recorder."),
    run_id: str = typer.Option(..., "--run", help="Run id: keys live under platoon/<run>/."),
    config: Path | None = typer.Option(None, "--config", help="TOML config."),
    robot: str | None = typer.Option(None, "--robot", help="Follower name for a controller."),
    connect: str = typer.Option(..., "--connect", help="Router endpoint, e.g. tcp/127.0.0.1:7447."),
    set_: list[str] = typer.Option([], "--set", help="Override a config key: section.key=value."),
    record: Path | None = typer.Option(None, "--record", help="Recorder output path."),
) -> None:
    """Start one node by hand (it may run on another host; see `platoon run --listen`)."""
    from agents.__main__ import KINDS, run_node, setup_logging

    if kind not in KINDS:
        _fail(f"kind must be one of {', '.join(KINDS)}, got {kind!r}")
    setup_logging()
    code = run_node(
        kind,
        run_id,
        str(config) if config else None,
        robot,
        connect,
        list(set_),
        str(record) if record else None,
    )
    raise typer.Exit(code)


def _recording(path: Path):
    """Read a recording for a command: exit 2 with one line if unreadable, warn if cut short."""
    from platoon.io.recording import RecordingError, read_recording

    try:
        rec = read_recording(path)
    except RecordingError as exc:
        _fail(str(exc))
    if rec.truncated:
        err.print(
            f"[yellow]warning:[/] {path} is truncated (no footer); reading what is there", highlight=False
        )
    if not rec.messages:
        _fail(f"{path}: no messages in the recording")
    return rec


@app.command()
def replay(
    recording: Path = typer.Argument(..., help="An MCAP recording of a run."),
    tolerance: float = typer.Option(0.0, min=0.0, help="Largest |delta omega| [rad/s] that still matches."),
    horizon: int | None = typer.Option(None, "--horizon", "-N", help="What-if: another horizon."),
    set_: list[str] = typer.Option([], "--set", help="What-if: override a config key."),
    publish: bool = typer.Option(False, "--publish", help="Play the recording onto Zenoh instead."),
    rate: float = typer.Option(1.0, min=0.0, help="--publish: speed factor (0: as fast as possible)."),
    listen: str | None = typer.Option(None, "--listen", help="--publish: router endpoint."),
) -> None:
    """Recompute the recorded commands from the recorded frames and compare, tick by tick."""
    from platoon.config import ConfigError
    from platoon.tools.replay import replay as run_replay

    rec = _recording(recording)
    if publish:
        from platoon.io.player import play

        n = play(rec, rate=rate, listen=listen, announce=lambda ep: console.print(f"publishing on {ep}"))
        console.print(f"published {n} messages")
        return
    overrides = list(set_) + ([f"mpc.horizon={horizon}"] if horizon is not None else [])
    try:
        res = run_replay(rec, overrides, tolerance)
    except (ConfigError, ValueError) as exc:
        _fail(str(exc))
    table = Table(title=f"replay of {recording.name}" + (f" with {' '.join(overrides)}" if overrides else ""))
    for col in ("robot", "commands", "mismatches", "max |d omega|"):
        table.add_column(col, justify="right")
    for robot, n in res.compared.items():
        bad = sum(1 for m in res.mismatches if m.robot == robot)
        table.add_row(robot, str(n), str(bad), f"{res.max_error[robot]:.3g}")
    console.print(table)
    if res.missing_frames:
        err.print(f"[yellow]warning:[/] {res.missing_frames} ticks used frames not in the recording")
    first = res.first
    if first is not None:
        console.print(
            f"first mismatch: {first.robot} at t = {first.t:.2f} s (tick {first.tick}): "
            f"recorded ({first.recorded[0]:.6g}, {first.recorded[1]:.6g}), "
            f"replayed ({first.replayed[0]:.6g}, {first.replayed[1]:.6g}) rad/s"
        )
    if not res.matched:
        raise typer.Exit(1)
    console.print("[green]all commands match[/]")


@app.command()
def info(recording: Path = typer.Argument(..., help="An MCAP recording of a run.")) -> None:
    """Channels, message counts, duration, config and versions of a recording."""
    rec = _recording(recording)
    times = [lt for msgs in rec.messages.values() for lt, _, _ in msgs]
    table = Table(title=f"{recording} (run {rec.run}{', truncated' if rec.truncated else ''})")
    table.add_column("channel")
    table.add_column("messages", justify="right")
    for topic in sorted(rec.messages):
        table.add_row(topic, str(len(rec.messages[topic])))
    console.print(table)
    console.print(
        f"duration: {(max(times) - min(times)) / 1e9:.3f} s sim, "
        f"{sum(len(v) for v in rec.messages.values())} messages"
    )
    console.print(f"versions: {json.dumps(rec.metadata.get('versions', {}))}")
    console.print(f"config: {json.dumps(rec.config)}")


@app.command()
def report(
    recording: Path = typer.Argument(..., help="An MCAP recording of a run."),
    out: Path = typer.Option(..., "--out", help="Directory for metrics.json and the figures."),
) -> None:
    """Metrics (metrics.json) and figures (PNG) of a recorded run."""
    from platoon.tools.analysis import summary
    from platoon.tools.plots import write_figures

    rec = _recording(recording)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        _fail(f"{out}: cannot create: {exc.strerror or exc}")
    metrics = summary(rec)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2, allow_nan=True))
    figs = write_figures(rec, out, metrics["decel_start"], metrics["string_stability"])
    ss = metrics["string_stability"]
    if ss["peak_ratio"]:
        console.print(
            f"string stability (t >= {ss['from_t']:g} s): max peak ratio {ss['max_peak_ratio']:.2f}, "
            f"max RMS ratio {ss['max_rms_ratio']:.2f}"
        )
    console.print(f"wrote {out / 'metrics.json'} and {len(figs)} figures")


def main() -> None:
    """Console-script entry point."""
    try:
        app()
    except KeyboardInterrupt:
        sys.exit(130)


if __name__ == "__main__":
    main()
