"""``platoon replay``, ``info`` and ``report``: what a recording says, and whether it replays."""

from __future__ import annotations

import json
import signal
from collections.abc import Mapping
from pathlib import Path

import typer
from rich.table import Table

from platoon.commands.common import (
    app,
    check_folder,
    check_listen_address,
    check_writable,
    console,
    err,
    fail,
    interrupt,
    print_tables,
    read_or_fail,
)
from platoon.io.machine import differences, machine_record
from platoon.io.messages import json_safe


@app.command()
def replay(
    recording: Path = typer.Argument(..., help="An MCAP recording of a run."),
    tolerance: float = typer.Option(0.0, min=0.0, help="Largest |delta omega| [rad/s] that still matches."),
    horizon: int | None = typer.Option(None, "--horizon", "-N", help="What-if: another horizon."),
    set_: list[str] = typer.Option([], "--set", help="What-if: override a config key."),
    publish: bool = typer.Option(False, "--publish", help="Play the recording onto Zenoh instead."),
    rate: float = typer.Option(1.0, min=0.0, help="--publish: speed factor (0: as fast as possible)."),
    listen: str | None = typer.Option(None, "--listen", help="--publish: router endpoint."),
    start: float | None = typer.Option(None, "--start", help="--publish: from this sim time t [s]."),
    end: float | None = typer.Option(None, "--end", help="--publish: up to this sim time t [s]."),
    topics: list[str] = typer.Option(
        [], "--topics", help="--publish: only keys matching this pattern (fnmatch; * crosses /). Repeatable."
    ),
    loop: bool = typer.Option(False, "--loop", help="--publish: play again from the start until Ctrl-C."),
    wait_for_subscribers: float = typer.Option(
        0.0,
        "--wait-for-subscribers",
        min=0.0,
        help="--publish: first wait up to this long [s] for a subscriber.",
    ),
    foxglove: str | None = typer.Option(
        None, "--foxglove", metavar="HOST:PORT", help="--publish: also serve what is played to Foxglove."
    ),
    json_out: Path | None = typer.Option(None, "--json", help="Also write the comparison as JSON."),
    ros2: int | None = typer.Option(
        None,
        "--ros2",
        metavar="DOMAIN",
        min=0,
        max=232,
        help="--publish: also publish the run's ROS 2 topics in this ROS domain, as platoon run --ros2 does.",
    ),
) -> None:
    """Recompute the recorded commands from the recorded frames and compare, tick by tick."""
    player_flags = {
        "--wait-for-subscribers": wait_for_subscribers or None,
        "--start": start,
        "--end": end,
        "--topics": topics or None,
        "--loop": loop or None,
        "--foxglove": foxglove,
        "--listen": listen,
        "--ros2": ros2,
    }
    _check_replay_flags(player_flags, publish, start, end, json_out, listen, foxglove)
    rec = read_or_fail(recording)
    if publish:
        from platoon.io.transport import parse_address

        _publish(
            rec,
            rate=rate,
            listen=listen,
            start=start,
            end=end,
            topics=topics,
            loop=loop,
            foxglove=parse_address(foxglove) if foxglove is not None else None,
            wait_for_subscribers=wait_for_subscribers,
            ros2=ros2,
        )
        return
    overrides = list(set_) + ([f"mpc.horizon={horizon}"] if horizon is not None else [])
    _compare(rec, recording, overrides, tolerance, json_out)


def _check_replay_flags(
    player_flags: Mapping[str, object],
    publish: bool,
    start: float | None,
    end: float | None,
    json_out: Path | None,
    listen: str | None,
    foxglove: str | None,
) -> None:
    """The flags of ``platoon replay`` go together, or exit 2 naming the first that does not."""
    given = [flag for flag, value in player_flags.items() if value is not None]
    if given and not publish:
        fail(f"{given[0]} goes with --publish")
    if start is not None and end is not None and end < start:
        fail(f"--end ({end:g}) is before --start ({start:g})")
    if json_out is not None:
        if publish:
            fail("--json goes with a comparison, not with --publish")
        check_writable("--json", json_out)
    if listen is not None:
        if not listen.startswith("tcp/"):
            fail(f"--listen: expected an endpoint like tcp/127.0.0.1:7447, got {listen!r}")
        check_listen_address("--listen", listen[len("tcp/") :])
    if foxglove is not None:
        check_listen_address("--foxglove", foxglove)


def _publish(rec, **kwargs) -> None:
    """``--publish``: play the recording onto Zenoh (and Foxglove), then say how much went out.

    Ctrl-C and SIGTERM stop the player, even if it was started with them ignored (a shell's
    background job, a parent that ignores SIGINT, passes that on).
    """
    from platoon.io.player import play

    domain = kwargs.get("ros2")
    if domain is not None:
        try:
            import rosbags  # noqa: F401
            import xxhash  # noqa: F401
        except ImportError:
            fail("--ros2 needs rosbags and xxhash: pip install 'platoon[ros2]'")

    def announce(endpoint: str) -> None:
        console.print(f"publishing on {endpoint}", highlight=False)
        if domain is not None:  # the player's router: no credentials
            line = f"ZENOH_CONFIG_OVERRIDE='connect/endpoints=[\"{endpoint}\"]'"
            env = f"RMW_IMPLEMENTATION=rmw_zenoh_cpp ROS_DOMAIN_ID={domain} {line}"
            console.print(
                f"ROS 2 (domain {domain}): export {env}", highlight=False, soft_wrap=True, markup=False
            )

    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, interrupt)
    n = play(
        rec,
        announce=announce,
        on_viewer=lambda url: console.print(f"foxglove: {url}", highlight=False, soft_wrap=True),
        **kwargs,
    )
    console.print(f"published {n} messages")


def _compare(rec, recording: Path, overrides: list[str], tolerance: float, json_out: Path | None) -> None:
    """Replay the controllers and compare: the table, the first mismatch, ``--json``; exit 1 if any."""
    from platoon.analysis.replay import replay as run_replay
    from platoon.config import ConfigError

    try:
        res = run_replay(rec, overrides, tolerance)
    except (ConfigError, ValueError) as exc:
        fail(str(exc))
    for line in res.notes:  # before the comparison: where the code came from, whether it changed
        console.print(f"[yellow]note:[/] {line}", highlight=False, soft_wrap=True)
    mismatches = {robot: sum(1 for m in res.mismatches if m.robot == robot) for robot in res.compared}
    rows = [
        [robot, str(n), str(mismatches[robot]), f"{res.max_error[robot]:.3g}"]
        for robot, n in res.compared.items()
    ]
    title = f"replay of {recording.name}" + (f" with {' '.join(overrides)}" if overrides else "")
    print_tables(title, ["robot", "commands", "mismatches", "max |d omega| [rad/s]"], rows)
    for robot, why in res.skipped.items():
        console.print(f"{robot}: skipped, {why}", highlight=False)
    _say_what_differs(rec, res)
    if json_out is not None:
        first = res.first
        figures = {
            "recording": str(recording),
            "overrides": overrides,
            "tolerance": tolerance,
            "matched": res.matched,
            "compared": res.compared,
            "mismatches": mismatches,
            "max_abs_domega": res.max_error,
            "first_mismatch": None if first is None else vars(first),
            "suboptimal_ticks": len(res.suboptimal),
            "missing_frames": res.missing_frames,
            "skipped": res.skipped,
        }
        json_out.write_text(json.dumps(json_safe(figures), indent=2, allow_nan=False, default=list))
    if not res.matched:
        raise typer.Exit(1)
    console.print("[green]all commands match[/]")


def _say_what_differs(rec, res) -> None:
    """The ticks out of budget, the frames missing, the first mismatch and how the machines differ."""
    if res.suboptimal:
        early = res.suboptimal[0]
        console.print(
            f"{len(res.suboptimal)} ticks ran out of their time budget in the run and decide otherwise "
            f"with the full search (first: {early.robot} at t = {early.t:.2f} s); not mismatches"
        )
    if res.missing_frames:
        err.print(f"[yellow]warning:[/] {res.missing_frames} ticks used frames not in the recording")
    first = res.first
    if first is None:
        return
    console.print(
        f"first mismatch: {first.robot} at t = {first.t:.2f} s (tick {first.tick}): "
        f"recorded ({first.recorded[0]:.6g}, {first.recorded[1]:.6g}), "
        f"replayed ({first.replayed[0]:.6g}, {first.replayed[1]:.6g}) rad/s",
        soft_wrap=True,
    )
    recorded_on = rec.metadata.get("machine")
    if recorded_on:
        # Answers should not depend on the machine (docs/design.md); say what differs anyway.
        for line in differences(dict(recorded_on), machine_record()):
            console.print(f"  recorded on another machine: {line}", highlight=False, soft_wrap=True)


@app.command()
def info(
    recording: Path = typer.Argument(..., help="An MCAP recording of a run."),
    json_out: Path | None = typer.Option(None, "--json", help="Also write what is shown as JSON."),
) -> None:
    """Channels, message counts, duration, the nodes that ran (provenance), config and versions."""
    if json_out is not None:
        check_writable("--json", json_out)
    rec = read_or_fail(recording)
    times = [lt for topic in rec.messages for lt, _ in rec.messages.raw(topic)]
    prefix = f"platoon/{rec.run}"
    title = f"{recording} (run {rec.run}{', truncated' if rec.truncated else ''}; /... is {prefix}/...)"
    table = Table(title=title)
    table.add_column("channel", no_wrap=True)
    table.add_column("schema")
    table.add_column("encoding")
    table.add_column("messages", justify="right")
    for topic in sorted(rec.messages, key=lambda t: (not t.startswith(prefix), t)):
        info = rec.channels.get(topic)
        shown = topic[len(prefix) :] if topic.startswith(prefix + "/") else topic
        table.add_row(
            shown,
            info.schema_name if info else "",
            info.encoding if info else "",
            str(len(rec.messages.raw(topic))),
        )
    console.print(table)
    console.print(
        f"duration: {(max(times) - min(times)) / 1e9:.3f} s sim, "
        f"{sum(len(rec.messages.raw(t)) for t in rec.messages)} messages"
    )
    nodes = rec.nodes
    if nodes:
        console.print(
            "nodes: " + ", ".join(f"{name}: {_provenance(n)}" for name, n in _in_order(nodes)),
            highlight=False,
        )
    faults = rec.topic("control/fault")
    if faults:  # the scenario's, as the launcher injected them
        said = [f"{m['fault']} of {m['node']} at t = {m['t']:g} s (tick {m.get('tick')})" for m in faults]
        console.print("faults: " + ", ".join(said), highlight=False, soft_wrap=True)
    done = rec.topic("world/done")
    if done and isinstance(done[-1].get("t"), (int, float)):
        sim, Ts = rec.config.get("sim", {}).get("duration", 0.0), rec.config.get("mpc", {}).get("Ts", 0.11)
        end = round(int(round(sim / Ts)) * Ts, 9)  # its last tick's end (Config.sim_end)
        reached = f"sim reached: {done[-1]['t']:g} s of {end:g} s ({done[-1].get('reason')})"
        console.print(reached, highlight=False)
    console.print(f"versions: {json.dumps(rec.metadata.get('versions', {}))}")
    if rec.metadata.get("machine"):
        console.print(f"machine: {json.dumps(rec.metadata['machine'])}", highlight=False)
    console.print(f"config: {json.dumps(rec.config)}")
    if json_out is not None:
        channels = {}
        for topic in rec.messages:
            ch = rec.channels.get(topic)
            channels[topic] = {
                "schema": ch.schema_name if ch else None,
                "encoding": ch.encoding if ch else None,
                "messages": len(rec.messages.raw(topic)),
            }
        figures = {
            "recording": str(recording),
            "run": rec.run,
            "truncated": rec.truncated,
            "duration_s": (max(times) - min(times)) / 1e9 if times else 0.0,
            "channels": channels,
            "versions": rec.metadata.get("versions", {}),
            "machine": rec.metadata.get("machine", {}),
            "config": rec.config,
            "nodes": nodes,
            "faults": faults,
            "sim_reached_s": done[-1]["t"] if done else None,
        }
        json_out.write_text(json.dumps(json_safe(figures), indent=2, allow_nan=False))


def _provenance(node: dict) -> str:
    """``pure_pursuit (platoon 0.1.0)``, or ``external`` for a node not platoon's own.

    A user's controller adds where its code came from: ``mymod:Mine (platoon 0.1.0; /path/mymod.py
    sha256 0123456789ab, package mine 1.2)``.
    """
    kind = str(node.get("kind", "?"))
    if not node.get("version"):
        return kind
    given = node.get("source")
    src: dict = given if isinstance(given, dict) else {}
    code = f"; {src['path']} sha256 {str(src.get('sha256', '?'))[:12]}" if src.get("path") else ""
    if src.get("package"):
        code += f", package {src['package']} {src.get('package_version', '')}".rstrip()
    return f"{kind} (platoon {node['version']}{code})"


def _in_order(nodes: dict) -> list:
    """Leader and followers first (f1, f2, ... in number order), then the other nodes by name."""

    def key(name: str) -> tuple:
        if name == "leader":
            return (0, 0, name)
        if name[:1] == "f" and name[1:].isdigit():
            return (1, int(name[1:]), name)
        return (2, 0, name)

    return sorted(nodes.items(), key=lambda kv: key(kv[0]))


@app.command()
def export(
    recording: Path = typer.Argument(..., help="An MCAP recording of a run."),
    out: Path = typer.Option(..., "--out", help="Directory for the tables (one file each)."),
    fmt: str = typer.Option(
        "csv",
        "--format",
        help="csv, parquet (needs pyarrow: platoon[analysis]) or rosbag2 (the ROS 2 topics of --ros2 as an "
        "MCAP bag with its metadata.yaml, in a new folder --out; needs platoon[ros2]).",
    ),
) -> None:
    """The recording as tables (poses, commands, frames, diagnostics, events), or as a rosbag2."""
    from platoon.analysis.export import FORMATS, write_tables

    if fmt == "rosbag2":
        _export_rosbag2(recording, out)
        return
    if fmt not in FORMATS:
        fail(f"--format: expected one of {', '.join([*FORMATS, 'rosbag2'])}, got {fmt!r}")
    if fmt == "parquet":
        try:
            import pyarrow  # noqa: F401
        except ImportError:
            fail("--format parquet needs pyarrow: pip install 'platoon[analysis]'")
    rec = read_or_fail(recording)
    check_folder("--out", out)
    try:
        paths = write_tables(rec, out, fmt)
    except OSError as exc:
        fail(f"{out}: cannot write: {exc.strerror or exc}")
    for name, path in paths.items():
        console.print(f"{name}: {path}", highlight=False)


def _export_rosbag2(recording: Path, out: Path) -> None:
    """``platoon export --format rosbag2``: the bag in the new folder ``out`` (an empty one is taken)."""
    try:
        from platoon.analysis.rosbag import write_rosbag2
    except ImportError:
        fail("--format rosbag2 needs rosbags and xxhash: pip install 'platoon[ros2]'")
    rec = read_or_fail(recording)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        fail(f"--out: {out} exists and is not an empty folder (a rosbag2 is a folder of its own)")
    check_folder("--out", out)
    if out.exists():
        out.rmdir()  # the writer makes the folder itself
    try:
        counts = write_rosbag2(rec, out)
    except OSError as exc:
        fail(f"{out}: cannot write: {exc.strerror or exc}")
    console.print(
        f"rosbag2: {out} ({sum(counts.values())} messages on {len(counts)} topics)", highlight=False
    )


@app.command()
def report(
    recording: Path = typer.Argument(..., help="An MCAP recording of a run."),
    out: Path = typer.Option(..., "--out", help="Directory for metrics.json and the figures."),
) -> None:
    """Metrics (metrics.json) and figures (PNG) of a recorded run."""
    from platoon.analysis.metrics import summary

    rec = read_or_fail(recording)
    check_folder("--out", out)
    # matplotlib takes a second to import: not before the input is known to be good.
    from platoon.analysis.plots import write_figures

    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        fail(f"{out}: cannot create: {exc.strerror or exc}")
    metrics = summary(rec)
    # Strict JSON: a figure that is undefined (a ratio along a chain of one) is null, not NaN.
    (out / "metrics.json").write_text(json.dumps(json_safe(metrics), indent=2, allow_nan=False))
    figs = write_figures(rec, out, metrics["decel_start"], metrics["string_stability"])
    ss = metrics["string_stability"]
    if ss["peak_ratio"]:
        console.print(
            f"string stability (t >= {ss['from_t']:g} s): max peak ratio {ss['max_peak_ratio']:.2f}, "
            f"max RMS ratio {ss['max_rms_ratio']:.2f}"
        )
    console.print(f"wrote {out / 'metrics.json'} and {len(figs)} figures")
