"""Start a run: its router, one process per node (or per group of controllers), then supervise and reap.

``launch`` is four steps, each a function of its own: :func:`plan` says which processes run which
nodes, :func:`start` starts them (the solver's kernels compiled first on a fresh install),
:class:`~platoon.runtime.supervisor.Supervisor` watches the run, and :func:`finish` ends what is
left and fills in the result.  Nothing of a run outlives ``launch``.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

from platoon.config import Config, config_differences, load_config
from platoon.control.registry import check_plugins
from platoon.errors import ConfigError
from platoon.io.bus import read_sent
from platoon.io.graph import RunGraph, Unit, run_graph
from platoon.io.messages import Keys, encode
from platoon.io.recording import recorded_counts
from platoon.runtime.injector import Injector, group_notes
from platoon.runtime.paths import RunPaths, new_run_id
from platoon.runtime.processes import Child, ForkServer, await_compile, end_all, own_code, spawn, warm_kernels
from platoon.runtime.router import RunRouter
from platoon.runtime.supervisor import LaunchResult, Supervisor
from platoon.shipped import resolve_config

__all__ = ["LaunchResult", "finish", "launch", "new_run_id", "plan", "start"]

log = logging.getLogger(__name__)

#: The logger of every runtime module: the launcher's log file takes what all of them say.
_RUNTIME_LOG = logging.getLogger("platoon.runtime")


def plan(
    graph: RunGraph,
    cfg: Config,
    common: list[str],
    paths: RunPaths,
    foxglove: str | None,
    external: tuple[str, ...],
    summarize: bool = False,
) -> list[Unit]:
    """The processes of a run in start order (:meth:`~platoon.io.graph.RunGraph.units`).

    Controllers go ``run.controllers_per_process`` to a process (0: one process per core); nodes
    in ``external`` are started by someone else and have none.  ``summarize``: the recorder
    writes the run's summary as it ends.
    """
    recorder = ("--record", str(paths.recording), *(("--summary",) if summarize else ()))
    extra = {"recorder": recorder, "viewer": ("--foxglove", str(foxglove))}
    return graph.units(cfg.run.controllers_per_process, external, tuple(common), extra)


def launch(
    cfg: Config,
    config_path: Path | None,
    overrides: list[str],
    *,
    record: Path | None = None,
    listen: str | None = None,
    on_tick: Callable[[float], None] | None = None,
    external: tuple[str, ...] = (),
    run_id: str | None = None,
    on_spawn: Callable[[dict[str, Child]], None] | None = None,
    log_level: str = "INFO",
    on_router: Callable[[str], None] | None = None,
    on_waiting: Callable[[list[str]], None] | None = None,
    foxglove: str | None = None,
    on_viewer: Callable[[str], None] | None = None,
    tls_dir: Path | None = None,
    on_compile: Callable[[], None] | None = None,
    summarize: bool = False,
) -> LaunchResult:
    """Run the platoon described by ``cfg`` (loaded from ``config_path`` + ``overrides``).

    The nodes load ``config_path`` + ``overrides``; a ``cfg`` that is not what those load (one
    made in code) is what they run all the same (:func:`_nodes_config`).

    Parameters
    ----------
    listen : str, optional
        Router endpoint; default a free port on ``tcp/127.0.0.1``.
    on_tick : callable, optional
        Called with the sim time of each clock tick (progress).
    external : tuple of str
        Nodes not to start here (``camera``, ``leader``, ``controller-f2``, ...): someone starts
        them by hand with ``platoon node``; the world waits for them (``run.startup_timeout``).
    run_id : str, optional
        Run id to use (default: a new one), so that hand-started nodes can know it in advance.
    on_spawn : callable, optional
        Called once with the node processes (name -> Popen), when all are started.
    log_level : str
        Logging threshold of every node (their logs go to ``<recording stem>.logs/``).
    on_router : callable, optional
        Called with the router's endpoint as soon as it listens (before any node starts).
    on_waiting : callable, optional
        Called, until the first tick, with the nodes not up yet whenever that list changes.
    foxglove : str, optional
        ``HOST:PORT``: start a viewer node serving the run to Foxglove there (port 0: any).
    on_viewer : callable, optional
        Called with the viewer's ``ws://`` address once its server listens.
    tls_dir : Path, optional
        With ``listen`` on ``tls/``: the router's certificate folder (ca.pem, cert.pem,
        key.pem); without it the run makes its own CA and certificates (the router's and one
        per external node, in the auth folder).  The run's own nodes connect over loopback TCP.
    on_compile : callable, optional
        Called if the solver's kernels are not cached yet, as their compile begins (the first
        run on a machine: seconds more of start-up).
    summarize : bool
        The recorder also holds the run as it writes and, once it has seen the end, writes the
        run's summary to ``<stem>.logs/summary.json`` (:func:`platoon.analysis.metrics.read_summary`):
        what ``platoon run``'s table reads instead of the file.
    """
    # A wrong controller kind or leader path: ConfigError before any process starts.
    check_plugins(cfg)
    run = run_id or new_run_id()
    keys = Keys(run)
    graph = run_graph(cfg, keys, viewer=foxglove is not None)
    paths = RunPaths.of(run, record)
    paths.logs.mkdir(parents=True, exist_ok=True)
    paths.summary.unlink(missing_ok=True)  # an earlier run's of this id (--overwrite): not this one's
    config_path, overrides = _nodes_config(cfg, config_path, overrides, paths.logs)
    handler = _log_to(paths.logs / "launcher.log", log_level)
    procs: dict[str, Child] = {}
    result = LaunchResult(run, paths.recording)
    t0 = time.monotonic()
    grace = 10.0
    router: RunRouter | None = None
    server: ForkServer | None = None
    injector: Injector | None = None
    try:
        # Importing the nodes' code while the router opens; Linux only (a forked node is the
        # launcher's child by PR_SET_CHILD_SUBREAPER): elsewhere each node is spawned.
        if cfg.run.fork_server and sys.platform.startswith("linux"):
            server = ForkServer(
                _server_args(run, config_path, overrides, log_level), _node_env(None), paths.logs
            )
        # Credentials, one per node, in <recording stem>.auth/ (0700), gone when the run ends.
        router = RunRouter(
            cfg,
            graph,
            paths.auth,
            listen=listen,
            tls_dir=tls_dir,
            external=external,
            done=lambda: result.done,
        )
        result.endpoint = router.endpoint
        log.info("run %s: router on %s", run, router.endpoint)
        if on_router is not None:
            on_router(router.endpoint)
        env = _node_env(router)
        common = _node_args(run, config_path, overrides, router.connect, log_level)
        units = plan(graph, cfg, common, paths, foxglove, external, summarize)
        start(cfg, units, procs, env, paths.logs, server, on_compile)
        if on_spawn is not None:
            on_spawn(dict(procs))
        injector, on_tick = _arm(cfg, units, router, procs, on_tick)
        assert router.session is not None
        Supervisor(
            cfg,
            graph,
            procs,
            {u.label: u for u in units},
            router.session,
            keys,
            clock=router.clock,
            done=router.done,
            viewer=router.viewer,
            events=router.events,
            ready=router.ready,
            result=result,
            on_tick=on_tick,
            restart=lambda unit: spawn(
                unit.label, [*unit.args, "--join"], env, paths.logs, append=True, server=server
            ),
            external=external,
            on_waiting=on_waiting,
            on_viewer=on_viewer,
        ).watch()
    except KeyboardInterrupt:
        _interrupted(router, keys, procs, result)
        grace = 1.0
    except BaseException:
        grace = 1.0  # anything else: end the nodes quickly
        raise
    finally:
        with _signals_noted() as noted:  # a stop that comes now must not cut the wind-up short
            _wind_up(result, procs, grace, router, server, injector, paths.logs)
        result.interrupted = result.interrupted or bool(noted)
        result.wall_time = (result.ended_at or time.monotonic()) - t0
        log.info("run %s over in %.2f s: %s", run, result.wall_time, result.done)
        _stop_logging(handler)
    return result


def _wind_up(
    result: LaunchResult,
    procs: dict[str, Child],
    grace: float,
    router: RunRouter | None,
    server: ForkServer | None,
    injector: Injector | None,
    logs: Path,
) -> None:
    """End the run's processes, then check its recording against what its nodes sent."""
    if injector is not None:
        injector.close()  # a node still held by a hang is resumed, to end with the rest
    finish(result, procs, grace, router)
    if server is not None:
        server.close()
    if not result.interrupted and "recorder" not in result.restarted:
        result.unrecorded = unrecorded(logs, result.recording)
    result.ended_at = time.monotonic()


def _arm(
    cfg: Config,
    units: list[Unit],
    router: RunRouter,
    procs: dict[str, Child],
    on_tick: Callable[[float], None] | None,
) -> tuple[Injector | None, Callable[[float], None] | None]:
    """The scenario's faults, armed: injected at their ticks on the processes as they are then."""
    if not cfg.faults:
        return None, on_tick
    for note in group_notes(cfg, units):
        log.warning("%s", note)
    assert router.session is not None
    injector = Injector(cfg, router.session.put, router.keys)
    injector.spawn(procs)
    return injector, _both(injector.tick, on_tick)


def _both(first: Callable[[float], None], then: Callable[[float], None] | None) -> Callable[[float], None]:
    """``first(t)``, then ``then(t)`` if given (two ``on_tick`` callbacks as one)."""

    def tick(t: float) -> None:
        first(t)
        if then is not None:
            then(t)

    return tick


def _nodes_config(
    cfg: Config, config_path: Path | None, overrides: list[str], logs: Path
) -> tuple[Path | None, list[str]]:
    """What the nodes load: ``config_path`` + ``overrides``, or ``cfg`` itself where that is not it.

    A caller in Python may hand :func:`launch` a config made in code (``cfg.replace(...)``):
    the nodes then load it, written whole to ``<logs>/config.json``, as the one-process engine
    runs it, instead of refusing the run's config as another.
    """
    try:
        same = not config_differences(cfg.to_dict(), load_config(config_path, overrides).to_dict())
    except ConfigError:
        same = False
    if same:
        return config_path, overrides
    path = logs / "config.json"
    path.write_text(json.dumps(cfg.to_dict(), indent=1))
    return path, []


def _node_args(
    run: str, config_path: Path | None, overrides: list[str], connect: str, log_level: str
) -> list[str]:
    """The arguments every node of the run is started with (after its kind)."""
    common = ["--run", run, "--config", str(resolve_config(config_path).resolve())]
    common += ["--connect", connect, "--log-level", log_level]
    for o in overrides:
        common += ["--set", o]
    return common


def _server_args(run: str, config_path: Path | None, overrides: list[str], log_level: str) -> list[str]:
    """The fork server's arguments: the run's config, as its nodes get it (no endpoint yet)."""
    args = ["--run", run, "--config", str(resolve_config(config_path).resolve()), "--log-level", log_level]
    for o in overrides:
        args += ["--set", o]
    return args


def _node_env(router: RunRouter | None) -> dict[str, str]:
    """The nodes' environment: this platoon's code (``own_code``), the launcher's PID, the credentials."""
    env = own_code()
    env["PLATOON_LAUNCHER_PID"] = str(os.getpid())  # a node ends when this process dies
    if router is not None and router.auth is not None:
        env["PLATOON_AUTH"] = str(router.auth.folder)  # the folder's path, never a password
    return env


@contextlib.contextmanager
def _signals_noted() -> Iterator[list[int]]:
    """Ctrl-C and SIGTERM noted (in the list yielded), not raised, for as long as this lasts.

    The run's nodes are being ended and its recording checked: a signal then (SIGTERM to every
    process of the run at once reaches the launcher as they end) must neither leave nodes behind
    nor skip the result; the run still counts as interrupted.  Off the main thread: nothing to do.
    """
    noted: list[int] = []
    old = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            if signal.getsignal(sig) is not signal.SIG_IGN:
                old[sig] = signal.signal(sig, lambda signum, frame: noted.append(signum))
        except ValueError:  # not the main thread
            break
    try:
        yield noted
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)


def _interrupted(router: RunRouter | None, keys: Keys, procs: dict[str, Child], result: LaunchResult) -> None:
    """Ctrl-C or SIGTERM, at any point (nodes still starting included).

    The world brakes every robot and ends the run, the recorder finishes the file, the rest are
    ended; the caller exits 130.  A second signal must not cut this short.
    """
    while True:
        try:
            for sig in (signal.SIGINT, signal.SIGTERM):
                try:
                    signal.signal(sig, signal.SIG_IGN)
                except ValueError:  # not the main thread: nothing to protect
                    pass
            break
        except KeyboardInterrupt:
            # A second signal before the first one's were ignored (SIGTERM to every process of
            # the run reaches this one twice): the same stop, not cut short.
            continue
    result.interrupted = True
    if router is not None and router.session is not None:
        router.session.put(keys.stop, encode({"reason": "interrupted"}))
    if "world" in procs:
        try:
            procs["world"].wait(timeout=1.5)
        except subprocess.TimeoutExpired:
            pass


def unrecorded(logs: Path, recording: Path) -> dict[str, int]:
    """Messages the run's nodes say they sent that its recording does not hold, per key.

    Each node ends its log with its counts (:func:`platoon.io.bus.sent_line`), the recorder's
    file with what it wrote (:func:`platoon.io.recording.recorded_counts`).  A node killed
    said nothing (nothing to check); a file with no counts (cut short: reported as such) none.
    """
    written = recorded_counts(recording)
    if written is None:
        return {}
    sent: dict[str, int] = {}
    for path in sorted(logs.glob("*.log")):
        try:
            text = path.read_text(errors="replace")
        except OSError:
            continue
        for counts in read_sent(text).values():
            for key, n in counts.items():
                sent[key] = sent.get(key, 0) + n
    return {k: n - written.get(k, 0) for k, n in sorted(sent.items()) if n > written.get(k, 0)}


def _writing(recording: Path) -> Callable[[str], bool]:
    """Whether the recorder is still writing the recording (it grew since last asked)."""
    last = -1

    def busy(name: str) -> bool:
        nonlocal last
        if name != "recorder":
            return False
        try:
            now = recording.stat().st_size
        except OSError:
            return False
        grew, last = now > last, now
        return grew

    return busy


def finish(result: LaunchResult, procs: dict[str, Child], grace: float, router: RunRouter | None) -> None:
    """End every node still running (``grace`` [s] first), note their exits, close the router.

    Nodes that had to be ended after the world's done (hung) fail the run with them.
    """
    ended = end_all(procs, grace=grace, busy=_writing(result.recording) if not result.interrupted else None)
    result.returncodes = {n: p.wait() for n, p in procs.items()}  # every one has ended
    if result.done is not None and not result.interrupted and not result.failed:
        result.hung = [n for n in ended if not n.startswith("compile-")]
        result.failed = list(result.hung)
    if router is not None:
        router.close()


def start(
    cfg: Config,
    units: list[Unit],
    procs: dict[str, Child],
    env: dict[str, str],
    log_dir: Path,
    server: ForkServer | None = None,
    on_compile: Callable[[], None] | None = None,
) -> None:
    """Start every unit into ``procs`` (each node name -> its process); the kernels compiled first.

    On a fresh install the solver's kernels are compiled in processes of their own
    (:func:`warm_kernels`) while the nodes without a solver start, before the controllers and the
    world do (each controller would compile them otherwise).  With a fork server that is ready
    every node is forked from it: those without a solver first, then the controllers and the
    world once it has built the run's solver (its kernels loaded from the cache).
    """
    solves = cfg.mpc.backend in ("enumeration", "brute") and any(_solves(u) for u in units)
    warms = warm_kernels(env, log_dir) if solves else []
    compilers = {f"compile-{i}": warm for i, warm in enumerate(warms, 1)}
    procs.update(compilers)  # reaped with the rest if anything fails meanwhile
    if server is not None:
        server.wait_ready(max(120.0, cfg.run.startup_timeout))  # not ready: nodes are spawned
    later = [u for u in units if _solves(u) or u.label == "world"]
    for unit in (u for u in units if u not in later):
        _start(unit, procs, env, log_dir, server)
    if compilers:
        log.info("compiling the solver's kernels (first run on this machine)")
        if on_compile is not None:
            on_compile()
        await_compile(warms, procs, timeout=max(120.0, cfg.run.startup_timeout))
        for name in compilers:
            del procs[name]
    if server is not None:
        server.load_solver(max(120.0, cfg.run.startup_timeout))  # while the nodes above start
    for unit in later:
        _start(unit, procs, env, log_dir, server)


def _start(
    unit: Unit, procs: dict[str, Child], env: dict[str, str], log_dir: Path, server: ForkServer | None
) -> None:
    """Start ``unit`` (forked by ``server`` if it can) as the process of each of its nodes."""
    procs.update(dict.fromkeys(unit.names, spawn(unit.label, list(unit.args), env, log_dir, server=server)))


def _solves(unit: Unit) -> bool:
    """Whether ``unit`` runs controllers (whose processes build a solver)."""
    return unit.label.startswith(("controller-", "controllers-"))


def _log_to(path: Path, level: str) -> logging.Handler:
    """Send the runtime's log to ``path`` (the run's log folder) for the run's duration."""
    handler = logging.FileHandler(path)
    handler.setFormatter(logging.Formatter("%(asctime)s %(name)s %(levelname)s: %(message)s"))
    handler.setLevel(level)
    _RUNTIME_LOG.addHandler(handler)
    _RUNTIME_LOG.setLevel(level)
    return handler


def _stop_logging(handler: logging.Handler) -> None:
    _RUNTIME_LOG.removeHandler(handler)
    handler.close()
