"""The ``platoon`` command line (typer).

Exit codes, for every command: 0 done, 1 a failure in the run, 2 bad usage, bad config or an
unreadable file (one clear line, never a traceback), 130 interrupted.
"""

from __future__ import annotations

import json
import shlex
import signal
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, NoReturn

import typer
from rich.progress import Progress
from rich.table import Table

from platoon.commands.common import (
    app,
    check_listen_address,
    check_plugins,
    check_writable,
    console,
    err,
    fail,
    interrupt,
    print_tables,
)
from platoon.config import Config, ConfigError, load_config
from platoon.errors import PlatoonError
from platoon.io.graph import run_graph
from platoon.io.messages import Keys, json_safe
from platoon.runtime.paths import RunPaths

if TYPE_CHECKING:
    from platoon.runtime.launcher import LaunchResult

__all__ = ["app", "main"]


@app.command()
def demo(
    config: Path | None = typer.Argument(None, help="TOML config (default configs/paper.toml)."),
    followers: int | None = typer.Option(
        None, "--followers", "-k", help="Number of followers [default: the config's, 1 in paper.toml]."
    ),
    duration: float | None = typer.Option(
        None, help="Sim time [s] [default: the config's, 18 in paper.toml]."
    ),
    set_: list[str] = typer.Option([], "--set", help="Override a config key: section.key=value."),
    record: Path | None = typer.Option(None, "--record", help="MCAP path (default recordings/<run>.mcap)."),
    json_out: Path | None = typer.Option(
        None, "--json", help="Also write the run's figures (wall and running time [s], gaps) as JSON."
    ),
) -> None:
    """The platoon in this one process (the local engine: camera, radio, maneuvers and all), recorded.

    The same run, byte for byte, as `platoon run --engine processes`; exit 1 when a follower
    came more than 5 mm closer than d_safe to its predecessor in ground truth.
    """
    flags = {"--followers": ("platoon.followers", followers), "--duration": ("sim.duration", duration)}
    cfg, _ = _run_config(config, list(set_), flags)
    _check_local(cfg, listen=None, tls_dir=None, external=[])
    if record is not None:
        check_writable("--record", record)
    if json_out is not None:
        check_writable("--json", json_out)
    res = _local_with_progress(cfg, record=record)
    if res.done is None or res.ticks == 0 or res.failed:
        fail(outcome(cfg, res)[1], code=1)
    full = _summary(res)
    p = cfg.mpc_params()
    columns = ["robot", "min gap [m]", "final gap [m]", "target [m]", "max |omega| [rad/s]",
               "infeasible steps", "solve median [ms]", "solve p99 [ms]"]  # fmt: skip
    rows = [
        [
            name,
            f"{m['min_gap_m']:.4f}",
            f"{m['final_gap_m']:.4f}",
            f"{p.desired_distance((0.0, 0.0)):.4f}",
            f"{m['max_abs_omega']:.3f}",
            str(m["infeasible_steps"]),
            f"{m['solve_ms_median']:.3f}",
            f"{m['solve_ms_p99']:.3f}",
        ]  # fmt: skip
        for name, m in full["followers"].items()
    ]
    print_tables(
        f"platoon demo: {cfg.leader.profile}, {_controller(cfg)}, {cfg.sim.duration:g} s sim in "
        f"{res.wall_time:.2f} s wall, {res.running_s:.2f} s running",
        columns,
        rows,
    )
    closest = min((m["min_gap_m"] for m in full["followers"].values()), default=float("nan"))
    if json_out is not None:
        figures = {
            "followers": cfg.platoon.followers,
            "ticks": res.ticks,
            "sim_duration_s": cfg.sim.duration,
            "wall_time_s": res.wall_time,
            "startup_s": res.startup_s,
            "running_s": res.running_s,
            "recording_s": res.recording_s,
            "min_gap_m": closest,
            "recording": str(res.recording),
        }
        json_out.write_text(json.dumps(json_safe(figures), indent=2, allow_nan=False))
    console.print(f"recording: {res.recording}", soft_wrap=True)
    if closest >= p.d_safe:
        console.print("[green]never closer than d_safe[/]")
    elif closest >= p.d_safe - 0.005:
        console.print(
            f"[yellow]closest {closest:.4f} m: within 5 mm of d_safe (PWA model error, held predecessor)[/]"
        )
    else:
        console.print(f"[red]came {p.d_safe - closest:.4f} m closer than d_safe[/]")
        raise typer.Exit(1)


def _summary(res: LaunchResult) -> dict:
    """The run's analysis summary, from what the run held if it can, else from its recording.

    The local engine holds the run; on the processes engine its recorder held it and wrote its
    summary as the run ended (``<stem>.logs/summary.json``).
    """
    from platoon.analysis.metrics import read_summary, summary
    from platoon.io.recording import read_recording
    from platoon.runtime.paths import RunPaths

    if res.kept is not None:
        return summary(res.kept)
    held = None if "recorder" in res.restarted else read_summary(RunPaths(res.recording).summary)
    return held if held is not None else summary(read_recording(res.recording))


@app.command()
def run(
    config: Path | None = typer.Argument(None, help="TOML config (default configs/paper.toml)."),
    followers: int | None = typer.Option(
        None, "--followers", "-k", help="Number of followers K [default: the config's, 1 in paper.toml]."
    ),
    horizon: int | None = typer.Option(
        None, "--horizon", "-N", help="MPC horizon N [default: the config's, 2 in paper.toml]."
    ),
    clock: str | None = typer.Option(
        None, "--clock", help="lockstep or realtime [default: the config's, lockstep in paper.toml]."
    ),
    duration: float | None = typer.Option(
        None, "--duration", help="Sim time [s] [default: the config's, 18 in paper.toml]."
    ),
    seed: int | None = typer.Option(
        None, "--seed", help="Seed of every noise source [default: the config's, 0]."
    ),
    record: Path | None = typer.Option(None, "--record", help="MCAP path (default recordings/<run>.mcap)."),
    set_: list[str] = typer.Option([], "--set", help="Override a config key: section.key=value."),
    listen: str | None = typer.Option(
        None,
        "--listen",
        help="Router endpoint, tcp/HOST:PORT or tls/HOST:PORT (default a free loopback port).",
    ),
    tls_dir: Path | None = typer.Option(
        None,
        "--tls-dir",
        help="--listen tls/...: the router's ca.pem, cert.pem, key.pem (default: made per run).",
    ),
    external: list[str] = typer.Option([], "--external", help="A node started by hand (e.g. controller-f1)."),
    run_id: str | None = typer.Option(None, "--run-id", help="Run id (default: a new one)."),
    overwrite: bool = typer.Option(
        False, "--overwrite", help="Replace the recording of a run id used before."
    ),
    controllers_per_process: int | None = typer.Option(
        None,
        "--controllers-per-process",
        help="Followers' controllers per OS process (default 0: one controller process per core).",
    ),
    verbose: bool = typer.Option(
        False, "--verbose", "-v", help="Log at DEBUG level (logs in recordings/<run>.logs/)."
    ),
    json_out: Path | None = typer.Option(
        None, "--json", help="Also write the run's figures (per follower, as the report's metrics) as JSON."
    ),
    foxglove: str | None = typer.Option(
        None,
        "--foxglove",
        metavar="HOST:PORT",
        help="Serve the run live to Foxglove at ws://HOST:PORT (8765 is its usual port; 0: any free one).",
    ),
    fault: list[str] = typer.Option(
        [],
        "--fault",
        metavar="NODE:KIND@T[:ARG]",
        help="Inject a fault (beside the config's [[faults]]): kill, exit1, exit0, hang (ARG wall s), "
        "drop (ARG probability), delay (ARG wall s) of NODE at sim time T, e.g. radio:kill@8. Repeatable.",
    ),
    engine: str | None = typer.Option(
        None,
        "--engine",
        help="processes (a process per node, over Zenoh) or local (every node in this process, the same "
        "bytes; lockstep) [default: the config's, processes].",
    ),
    ros2: int | None = typer.Option(
        None,
        "--ros2",
        metavar="DOMAIN",
        help='Publish the run to ROS 2 in this ROS domain, as rmw_zenoh does (run.ros2; README, "ROS 2").',
    ),
) -> None:
    """Run the platoon (separate processes over Zenoh, or all in this process) and record it to MCAP."""
    from platoon.runtime.paths import RunPaths, new_run_id

    flags = {
        "--followers": ("platoon.followers", followers),
        "--horizon": ("mpc.horizon", horizon),
        "--duration": ("sim.duration", duration),
        "--seed": ("sim.seed", seed),
        "--controllers-per-process": ("run.controllers_per_process", controllers_per_process),
        "--clock": ("run.clock", clock),
        "--engine": ("run.engine", engine),
    }
    if ros2 is not None:  # before the faults: a fault may strike the bridge
        if not 0 <= ros2 <= 232:
            fail(f"--ros2: expected a ROS domain from 0 to 232, got {ros2}")
        set_ = [f"run.ros2={ros2}", *set_]
    cfg, overrides = _run_config(config, [*set_, *_fault_overrides(config, list(set_), fault)], flags)
    _say_faults(cfg)
    _check_endpoints(listen, tls_dir, foxglove)
    _check_external(cfg, external)
    _warn_plans(cfg)
    _say_layout(cfg)
    if cfg.run.engine == "local":
        _check_local(cfg, listen=listen, tls_dir=tls_dir, external=external)
    run_id = run_id or new_run_id()
    paths = RunPaths.of(run_id, record)
    if paths.recording.exists() and not overwrite:
        fail(
            f"{paths.recording} exists (run id {run_id} was used before): "
            "give another --run-id, or --overwrite"
        )
    check_writable("--record", paths.recording)
    if json_out is not None:
        check_writable("--json", json_out)
    if cfg.run.engine == "local":
        res = _local_with_progress(
            cfg,
            run_id=run_id,
            record=paths.recording,
            foxglove=foxglove,
            log_level="DEBUG" if verbose else "INFO",
        )
        _end_run(cfg, res, json_out)
        return
    joining = _Joining(cfg, run_id, config, overrides, paths, tuple(external), listen, tls_dir)
    res = _launch_with_progress(
        cfg,
        config,
        overrides,
        record=record,
        listen=listen,
        external=tuple(external),
        run_id=run_id,
        log_level="DEBUG" if verbose else "INFO",
        on_router=joining.announce,
        foxglove=foxglove,
        tls_dir=tls_dir,
        summarize=True,  # the table below, from what the recorder held
    )
    _end_run(cfg, res, json_out)


def _run_config(
    config: Path | None, set_: list[str], flags: Mapping[str, tuple[str, object]]
) -> tuple[Config, list[str]]:
    """The run's config and the overrides its nodes get: ``--set`` and the flags given.

    The nodes get the flags as overrides; errors name the flag the user typed.
    """
    given = [(flag, key, value) for flag, (key, value) in flags.items() if value is not None]
    overrides = set_ + [
        f'{key}="{value}"' if isinstance(value, str) else f"{key}={value}" for _, key, value in given
    ]
    try:
        cfg = load_config(config, set_)
        for flag, key, value in given:
            cfg = cfg.replace(key, value, source=flag)
        run_graph(cfg, Keys("check"))  # a config is valid only if its node graph and messages can be built
    except ConfigError as exc:
        fail(str(exc))
    return check_plugins(cfg), overrides


def _check_endpoints(listen: str | None, tls_dir: Path | None, foxglove: str | None) -> None:
    """``--listen``, ``--tls-dir`` and ``--foxglove``: usable, or exit 2 (clear text: a warning)."""
    if listen is not None and not listen.startswith(("tcp/", "tls/")):
        fail(f"--listen: expected an endpoint like tcp/127.0.0.1:7447 or tls/HOST:PORT, got {listen!r}")
    if tls_dir is not None:
        if listen is None or not listen.startswith("tls/"):
            fail("--tls-dir goes with --listen tls/HOST:PORT")
        from platoon.io.tls import check_folder as check_tls

        try:
            check_tls(tls_dir)
        except PlatoonError as exc:
            fail(str(exc))
    if listen is not None and listen.startswith("tcp/"):
        from platoon.io.transport import endpoint_host

        if endpoint_host(listen) not in ("127.0.0.1", "localhost", "::1"):
            err.print(
                f"[yellow]warning:[/] --listen {listen} without TLS: anyone who reaches that address sees "
                "the run's traffic in clear (credentials included); use tls/" + listen[len("tcp/") :],
                highlight=False,
                soft_wrap=True,
            )
    if foxglove is not None:
        check_listen_address("--foxglove", foxglove)


def _fault_overrides(config: Path | None, set_: list[str], given: list[str]) -> list[str]:
    """``--fault`` lines as the one ``--set faults=[...]`` the nodes get: the config's and these."""
    if not given:
        return []
    from platoon.problem.faults import faults_override, parse_fault

    try:
        added = [parse_fault(text) for text in given]
        base = load_config(config, set_).faults
    except ConfigError as exc:
        fail(str(exc))
    return [faults_override([*base, *added])]


def _say_faults(cfg: Config) -> None:
    """In the run's header: the scenario's faults, in time order."""
    for f in cfg.faults:
        err.print(f"fault: {f.describe()}", highlight=False, soft_wrap=True)


def _say_layout(cfg: Config) -> None:
    """In the run's header: a shift the layout made to fit the chain in the camera field."""
    dx, dy = cfg.layout_shift()
    if dx or dy:
        x, y = cfg.leader.x + dx, cfg.leader.y + dy
        err.print(
            f"layout: the chain is shifted by ({dx:.3f}, {dy:.3f}) m to fit the camera field; the leader "
            f'starts at ({x:.3f}, {y:.3f}) m (platoon.fit = "shift"; "fixed" keeps it where configured)',
            highlight=False,
            soft_wrap=True,
        )


def _warn_plans(cfg: Config) -> None:
    """In the run's header: a kind that hears plans over the radio but does not use them."""
    from platoon.control.registry import plan_warnings

    try:
        lines = plan_warnings(cfg)
    except PlatoonError:
        return  # a kind that does not resolve: the launch refuses it in its own one line
    for line in lines:
        err.print(f"[yellow]warning:[/] {line}", highlight=False, soft_wrap=True)


def _check_local(cfg: Config, *, listen: str | None, tls_dir: Path | None, external: list[str]) -> None:
    """What cannot exist in one process: exit 2 with one line naming the flag or key."""
    from agents.local import check_local

    for flag, given in (("--external", external), ("--listen", listen), ("--tls-dir", tls_dir)):
        if given:
            fail(f"{flag} needs --engine processes: the local engine runs every node in this process")
    try:
        check_local(cfg)
    except PlatoonError as exc:
        fail(str(exc))


def _check_external(cfg: Config, external: list[str]) -> None:
    """Every ``--external`` a node of this run, or exit 2."""
    known = run_graph(cfg, Keys("check")).needed()
    for name in external:
        if name not in known:
            fail(f"--external: {name!r} is not a node of this run (nodes: {', '.join(known)})")


@dataclass(frozen=True)
class _Joining:
    """What the user needs to start the external nodes of a run by hand, said once the router listens."""

    cfg: Config
    run_id: str
    config: Path | None
    overrides: list[str]
    paths: RunPaths
    external: tuple[str, ...]
    listen: str | None
    tls_dir: Path | None

    def announce(self, endpoint: str) -> None:
        """Print each external node's ``platoon node`` command line (nothing when there is none)."""
        from platoon.io.auth import credential_file
        from platoon.io.tls import client_folder

        if self.cfg.run.ros2 >= 0:
            _say_ros2(self.cfg, endpoint, self.paths.auth)
        if not self.external:
            return
        if self.listen is None:
            err.print(
                f"[yellow]warning:[/] the router listens on loopback only ({endpoint}): a node on "
                "another host cannot reach it (give --listen)",
                highlight=False,
                soft_wrap=True,
            )
        console.print("start the external nodes with:", highlight=False)
        folder = self.paths.auth
        for name in self.external:
            auth = credential_file(folder, name) if self.cfg.run.secure else None
            tls = None
            if endpoint.startswith("tls/"):
                tls = client_folder(folder, name) if self.tls_dir is None else Path("CLIENT-CERT-DIR")
            command = join_command(name, self.run_id, self.config, self.overrides, endpoint, auth, tls)
            console.print("  " + command, highlight=False, soft_wrap=True, markup=False)
        if self.cfg.run.secure:
            console.print(
                "  (copy each --auth file to its host first: the run's credentials, gone when it ends)",
                highlight=False,
                soft_wrap=True,
            )


def _say_ros2(cfg: Config, endpoint: str, folder: Path) -> None:
    """How a ROS 2 tool reaches the run: rmw_zenoh's environment, with the ROS clients' credential."""
    from platoon.io.auth import read_credential
    from platoon.io.ros2 import zenoh_override

    auth = read_credential(folder, "ros2-client") if cfg.run.secure else None
    env = f"RMW_IMPLEMENTATION=rmw_zenoh_cpp ROS_DOMAIN_ID={cfg.run.ros2} "
    env += f"ZENOH_CONFIG_OVERRIDE='{zenoh_override(endpoint, auth)}'"
    console.print(
        f"ROS 2 (domain {cfg.run.ros2}): export {env}", highlight=False, soft_wrap=True, markup=False
    )


def _launch_with_progress(cfg: Config, config: Path | None, overrides: list[str], **kwargs) -> LaunchResult:
    """:func:`~platoon.runtime.launcher.launch` with a progress bar; a usage error exits 2.

    Ctrl-C and SIGTERM shut the run down, even if this process was started with them ignored
    (a shell's background job, or a parent that ignores SIGINT, passes that on).
    """
    from platoon.runtime.launcher import launch

    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, interrupt)
    with Progress(console=console, transient=True) as prog:
        task = prog.add_task("starting", total=cfg.sim.duration)

        def waiting(missing: list[str]) -> None:
            prog.update(task, description=f"waiting for {', '.join(missing)}" if missing else "starting")

        try:
            return launch(
                cfg,
                config,
                overrides,
                on_tick=lambda t: prog.update(task, completed=t, description="sim time"),
                on_waiting=waiting,
                on_viewer=lambda url: console.print(f"foxglove: {url}", highlight=False, soft_wrap=True),
                on_compile=lambda: prog.update(task, description="compiling the solver (first run here)"),
                **kwargs,
            )
        except PlatoonError as exc:
            fail(str(exc), code=exc.exit_code)


def _local_with_progress(cfg: Config, **kwargs) -> LaunchResult:
    """:class:`~agents.local.LocalEngine`'s run with a progress bar; a usage error exits 2.

    Ctrl-C and SIGTERM stop the run (the robots braked, the recording finished), exit 130.
    The recording's file is written by a process of its own where there is another core.
    """
    import os

    from agents.local import LocalEngine

    with Progress(console=console, transient=True) as prog:
        task = prog.add_task("starting", total=cfg.sim.duration)
        try:
            return LocalEngine(
                cfg,
                on_tick=lambda t: prog.update(task, completed=t, description="sim time"),
                on_viewer=lambda url: console.print(f"foxglove: {url}", highlight=False, soft_wrap=True),
                write_apart=len(os.sched_getaffinity(0)) > 1,
                **kwargs,
            ).run()
        except PlatoonError as exc:
            fail(str(exc), code=exc.exit_code)


def outcome(cfg: Config, res: LaunchResult) -> tuple[int, str]:
    """A run's exit code and its last line (:func:`platoon.runtime.supervisor.outcome`)."""
    from platoon.runtime.supervisor import outcome as said

    return said(cfg, res)


def _end_run(cfg: Config, res: LaunchResult, json_out: Path | None) -> None:
    """Say how the run went (the table, the last line), write ``--json``, exit with the run's code."""
    code, line = outcome(cfg, res)
    if res.interrupted:
        err.print(line)
        raise typer.Exit(code)
    if res.missing or res.done is None or res.ticks == 0:
        fail(line, code=code)
    metrics = print_run_table(cfg, res)
    if json_out is not None:
        json_out.write_text(json.dumps(json_safe(res.figures(cfg, metrics)), indent=2, allow_nan=False))
    if line:
        err.print(line, style="red", highlight=False, soft_wrap=True)
    if code:
        raise typer.Exit(code)


def join_command(
    node: str,
    run_id: str,
    config: Path | None,
    overrides: list[str],
    endpoint: str,
    auth: Path | None = None,
    tls: Path | None = None,
) -> str:
    """The command that starts ``node`` of this run on another host (``auth``: its credentials)."""
    from platoon.shipped import CONFIG_DIR, resolve_config

    kind, _, robot = node.partition("-")
    path = resolve_config(config).resolve()
    # A shipped config goes by its name (the other host has the same package); others by path.
    label = path.stem if path.parent == CONFIG_DIR.resolve() else str(config)
    words = ["platoon", "node", kind, "--run", run_id] + (["--robot", robot] if robot else [])
    words += ["--config", label] + [w for o in overrides for w in ("--set", o)] + ["--connect", endpoint]
    if auth is not None:
        words += ["--auth", str(auth)]
    if tls is not None:
        words += ["--tls-dir", str(tls)]
    return shlex.join(words)


def _controller(cfg: Config) -> str:
    """The followers' controller in a title: the MPC's horizon, or the kind."""
    kind = cfg.controller.kind
    return f"N={cfg.mpc.horizon}" if kind == "hybrid_mpc" else kind


def _reached(cfg: Config, res: LaunchResult) -> str:
    """`` (reached 13.2 s)`` when the run ended before its duration (a fault, a stop)."""
    t = (res.done or {}).get("t")
    return f" (reached {t:g} s)" if isinstance(t, (int, float)) and t < cfg.sim_end - 1e-9 else ""


def print_run_table(cfg: Config, res: LaunchResult) -> dict:
    """Print the per-follower figures of a finished run; returns its analysis summary."""
    full = _summary(res)
    metrics = full["followers"]
    title = (
        f"run {res.run}: {cfg.platoon.followers} follower{'s' if cfg.platoon.followers != 1 else ''}, "
        f"{_controller(cfg)}, {cfg.run.clock}, {cfg.sim.duration:g} s sim{_reached(cfg, res)} in "
        f"{res.wall_time:.2f} s wall, "
        f"{res.running_s:.2f} s running"
    )
    # "own": against the controller's declared d_des; "common": the run's yardstick, alike for all.
    columns = ["robot", "RMS err, own [m]", "spacing RMS, common [m]", "min gap [m]", "final gap [m]",
               "max |omega| [rad/s]", "infeasible steps", "solve med [ms]", "solve p99 [ms]"]  # fmt: skip
    rows = [
        [
            name,
            f"{m['rms_tracking_error_m']:.4f}",
            f"{m['common_spacing_error_rms_m']:.4f}",
            f"{m['min_gap_m']:.4f}",
            f"{m['final_gap_m']:.4f}",
            f"{m['max_abs_omega']:.3f}",
            str(m["infeasible_steps"]),
            f"{m['solve_ms_median']:.3f}",
            f"{m['solve_ms_p99']:.3f}",
        ]
        for name, m in metrics.items()
    ]
    if any("fallback_share" in m for m in metrics.values()):  # a radio run: the share without a plan
        columns.append("fallback")
        for row, m in zip(rows, metrics.values()):
            row.append(f"{m['fallback_share']:.1%}" if "fallback_share" in m else "-")
    print_tables(title, columns, rows)
    done = res.done or {}
    extra = f", deadline misses: {done.get('deadline_misses', 0)}" if cfg.run.clock == "realtime" else ""
    hits = done.get("collisions", 0)
    # Robots that collided: said where the eye lands, in the warning colour, not only in the table.
    said = f"[yellow]{hits} collision{'s' if hits != 1 else ''}[/yellow]" if hits else "collisions: 0"
    console.print(f"recording: {res.recording} ({said}{extra})", soft_wrap=True)
    return full


@app.command()
def configs(
    keys: bool = typer.Option(False, "--keys", help="List every config key: type, default, unit, range."),
) -> None:
    """The configs that ship with platoon: give a name to `platoon run` instead of a path."""
    from platoon.shipped import CONFIG_DIR, describe, shipped_configs

    if keys:
        # One table, the long ranges wrapped: a key's row reads across (not split into panels).
        from rich.markup import escape

        from platoon.config import config_keys

        table = Table(title=escape("config keys (--set key=value; per robot: [robots.<name>.<section>])"))
        for col in ("key", "type", "default", "unit", "range", "per robot"):
            table.add_column(col, no_wrap=col in ("key", "type"), overflow="fold")
        for k in config_keys():
            cells = (k["key"], k["type"], k["default"], k["unit"], k["range"], k["per_robot"])
            table.add_row(*map(escape, cells))
        console.print(table)
        return

    table = Table(title=f"shipped configs ({CONFIG_DIR})")
    table.add_column("name")
    table.add_column("what")
    for name, path in shipped_configs().items():
        table.add_row(name, describe(path))
    console.print(table)


@app.command()
def controllers() -> None:
    """The follower controllers there are: give one to `--set controller.kind=NAME`."""
    from platoon.control.registry import GROUP, available

    table = Table(title=f'follower controllers (shipped, entry points "{GROUP}"; or "package.module:Class")')
    table.add_column("kind")
    table.add_column("class")
    for name, where in available().items():
        table.add_row(name, where)
    console.print(table)


@app.command()
def node(
    kind: str = typer.Argument(..., help="world, camera, radio, controller, leader, recorder or viewer."),
    run_id: str = typer.Option(..., "--run", help="Run id: keys live under platoon/<run>/."),
    config: Path | None = typer.Option(None, "--config", help="TOML config: a file or a shipped name."),
    robot: str | None = typer.Option(None, "--robot", help="Follower name for a controller."),
    connect: str = typer.Option(..., "--connect", help="Router endpoint, e.g. tcp/127.0.0.1:7447."),
    set_: list[str] = typer.Option([], "--set", help="Override a config key: section.key=value."),
    record: Path | None = typer.Option(None, "--record", help="Recorder output path."),
    foxglove: str = typer.Option(
        "127.0.0.1:8765", "--foxglove", metavar="HOST:PORT", help="Viewer: where its Foxglove server listens."
    ),
    verbose: bool = typer.Option(
        False, "--verbose", "-v", help="Log what the node does (else problems only)."
    ),
    auth: Path | None = typer.Option(
        None,
        "--auth",
        help='Its credentials, a JSON file {"user": ..., "password": ...} (the run prints which).',
    ),
    tls_dir: Path | None = typer.Option(
        None,
        "--tls-dir",
        help="--connect tls/...: a folder with ca.pem, cert.pem, key.pem (the run prints which).",
    ),
) -> None:
    """Start one node by hand (it may run on another host; see `platoon run --listen`)."""
    from agents.__main__ import KINDS, run_node, setup_logging

    if kind not in KINDS:
        fail(f"kind must be one of {', '.join(KINDS)}, got {kind!r}")
    if kind == "viewer":
        check_listen_address("--foxglove", foxglove)
    setup_logging("INFO" if verbose else "WARNING")
    code = run_node(
        kind,
        run_id,
        str(config) if config else None,
        robot,
        connect,
        list(set_),
        str(record) if record else None,
        foxglove=foxglove,
        auth=str(auth) if auth else None,
        tls_dir=str(tls_dir) if tls_dir else None,
    )
    raise typer.Exit(code)


# The benchmark and recording commands add themselves to app after run and node (--help's order).
from platoon.commands import bench, check, recordings, sweep  # noqa: E402, F401


def main() -> None:
    """Console-script entry point: a usage error is one line on stderr and exit 2."""
    from typer.exceptions import TyperException

    try:
        code = app(standalone_mode=False)
    except (KeyboardInterrupt, typer.Abort):
        _exit(130)
    except typer.Exit as exc:
        _exit(exc.exit_code)
    except TyperException as exc:
        if type(exc).__name__ == "NoArgsIsHelpError":  # a bare command: its help, as always
            exc.show()  # type: ignore[attr-defined]
            _exit(exc.exit_code)
        # click's way is usage, a hint and the error on three lines; one is enough, with the hint.
        ctx = getattr(exc, "ctx", None)
        where = ctx.command_path if ctx is not None else "platoon"
        err.print(
            f"error: {exc.format_message()} (see '{where} --help')",
            markup=False,
            highlight=False,
            soft_wrap=True,
        )
        _exit(exc.exit_code)
    _exit(code if isinstance(code, int) else 0)


def _exit(code: int) -> NoReturn:
    """End the process with ``code`` once everything it wrote is out.

    The command's files are closed and its output flushed here; the interpreter's own shutdown
    (freeing a run's worth of objects: most of a second after a long one-process run) is not
    waited for.
    """
    import logging
    import os

    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    logging.shutdown()
    os._exit(code)


if __name__ == "__main__":
    main()
