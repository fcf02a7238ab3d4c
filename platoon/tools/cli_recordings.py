"""``platoon replay``, ``info`` and ``report``: what a recording says, and whether it replays."""

from __future__ import annotations

import json
from pathlib import Path

import typer
from rich.table import Table

from platoon.tools.cli_common import app, console, err, fail, read_or_fail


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

    rec = read_or_fail(recording)
    if publish:
        from platoon.io.player import play

        n = play(rec, rate=rate, listen=listen, announce=lambda ep: console.print(f"publishing on {ep}"))
        console.print(f"published {n} messages")
        return
    overrides = list(set_) + ([f"mpc.horizon={horizon}"] if horizon is not None else [])
    try:
        res = run_replay(rec, overrides, tolerance)
    except (ConfigError, ValueError) as exc:
        fail(str(exc))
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
    rec = read_or_fail(recording)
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

    rec = read_or_fail(recording)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        fail(f"{out}: cannot create: {exc.strerror or exc}")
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
