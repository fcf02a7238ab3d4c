"""Start a run: a Zenoh router on loopback, one process per node, then wait and reap.

Every child is started in its own session (process group) and ended by its PID when the run is
over or fails; nothing of a run outlives ``launch``.
"""

from __future__ import annotations

import logging
import os
import secrets
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import zenoh

from platoon.config import Config
from platoon.control.chain import node_names
from platoon.errors import UsageError
from platoon.io.bus import free_port, open_router
from platoon.io.messages import Keys, encode, parse
from platoon.shipped import resolve_config

__all__ = ["LaunchResult", "launch", "new_run_id", "auto_grouping"]

log = logging.getLogger(__name__)


def auto_grouping(followers: int, cores: int | None = None) -> int:
    """Controllers per process that give one controller process per CPU core."""
    cores = cores or os.cpu_count() or 1
    return max(1, -(-followers // cores))


def new_run_id() -> str:
    """A run id that sorts by time and never repeats."""
    return time.strftime("%Y%m%d-%H%M%S") + "-" + secrets.token_hex(3)


@dataclass
class LaunchResult:
    """How a run went: its id and recording, each node's exit code, the world's done message."""

    run: str
    recording: Path
    returncodes: dict[str, int] = field(default_factory=dict)
    wall_time: float = 0.0
    done: dict | None = None
    failed: list[str] = field(default_factory=list)
    interrupted: bool = False
    restarted: list[str] = field(default_factory=list)
    #: when (time.monotonic()) the launcher saw each failed node go
    seen_failing: dict[str, float] = field(default_factory=dict)
    #: the router's endpoint, where nodes connect
    endpoint: str = ""
    #: clock ticks that ran (0: the run never started)
    ticks: int = 0

    @property
    def missing(self) -> list[str]:
        """Nodes that had not joined when the world gave up waiting (``run.startup_timeout``)."""
        return list(self.done.get("missing", [])) if self.done is not None else []

    @property
    def ok(self) -> bool:
        """Whether the run went its whole duration with no node failing."""
        return (
            self.done is not None
            and self.done.get("reason") == "duration"
            and not self.failed
            and all(c == 0 for c in self.returncodes.values())
        )


def _popen(argv: list[str], log_path: Path, env: dict[str, str]) -> subprocess.Popen:
    """A child in its own session, its output in ``log_path``."""
    out = open(log_path, "wb")
    try:
        return subprocess.Popen(
            argv,
            stdout=out,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=env,
            start_new_session=True,
        )
    finally:
        out.close()


def _spawn(name: str, args: list[str], env: dict[str, str], log_dir: Path) -> subprocess.Popen:
    proc = _popen([sys.executable, "-m", "agents", *args], log_dir / f"{name}.log", env)
    log.debug("started %s (pid %d)", name, proc.pid)
    return proc


_WARM = "from platoon.control.mpc import HybridMPC, MPCParams; HybridMPC(MPCParams())"


def kernels_cached() -> bool:
    """Whether the solver's compiled kernels are in numba's cache beside their sources.

    Looked up without importing numba (a quarter of a second): the cache index files in the
    ``__pycache__`` folders of :mod:`platoon.solvers.kernels`, :mod:`platoon.solvers.dense` and
    :mod:`platoon.control.compiled`.
    """
    here = Path(__file__).resolve().parents[1]
    return all(
        any((here / folder / "__pycache__").glob(f"{module}.*.nbi"))
        for folder, module in (("solvers", "kernels"), ("solvers", "dense"), ("control", "compiled"))
    )


def _warm_kernels(env: dict[str, str], log_dir: Path) -> subprocess.Popen | None:
    """Compile the kernels in one process before the controllers start, if not yet cached.

    On a fresh install every controller process would otherwise compile them at once (~5 s of
    CPU each), and a long chain could miss ``run.startup_timeout``.
    """
    if kernels_cached():
        return None
    return _popen([sys.executable, "-c", _WARM], log_dir / "compile.log", env)


def _end(procs: dict[str, subprocess.Popen], grace: float) -> None:
    deadline = time.monotonic() + grace
    for p in procs.values():
        left = deadline - time.monotonic()
        try:
            p.wait(timeout=max(left, 0.01))
        except subprocess.TimeoutExpired:
            pass
    for p in procs.values():
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    for p in procs.values():
        try:
            p.wait(timeout=2.0)
        except subprocess.TimeoutExpired:
            log.warning("pid %d ignored SIGTERM: killed", p.pid)
            p.kill()
            p.wait()


def _open_router(listen: str | None, **secure) -> tuple[zenoh.Session, str]:
    """A router on ``listen``, or on a free loopback port (another one if it was taken meanwhile)."""
    if listen is not None:
        try:
            return open_router(listen, **secure), listen
        except zenoh.ZError as exc:
            log.debug("listen on %s: %s", listen, exc)
            raise UsageError(
                f"--listen: cannot listen on {listen} (in use, or not an address of this host)"
            ) from None
    for attempt in range(1, 5):
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        try:
            return open_router(endpoint, **secure), endpoint
        except zenoh.ZError:
            log.debug("port of %s taken meanwhile (attempt %d)", endpoint, attempt)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    return open_router(endpoint, **secure), endpoint  # the fifth attempt: its error is the caller's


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
    on_spawn: Callable[[dict[str, subprocess.Popen]], None] | None = None,
    log_level: str = "INFO",
    on_router: Callable[[str], None] | None = None,
    on_waiting: Callable[[list[str]], None] | None = None,
    foxglove: str | None = None,
    on_viewer: Callable[[str], None] | None = None,
    tls_dir: Path | None = None,
) -> LaunchResult:
    """Run the platoon described by ``cfg`` (loaded from ``config_path`` + ``overrides``).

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
    """
    run = run_id or new_run_id()
    keys = Keys(run)
    recording = record if record is not None else Path("recordings") / f"{run}.mcap"
    log_dir = recording.parent / f"{recording.stem}.logs"
    log_dir.mkdir(parents=True, exist_ok=True)
    handler = _log_to(log_dir / "launcher.log", log_level)
    # Credentials, one per node, in <recording stem>.auth/ (0700), gone when the run ends.
    auth = None
    secure: dict = {}
    if cfg.run.secure:
        from platoon.io.auth import RunAuth, access_control

        nodes = [*node_names(cfg.platoon.followers), "world", "viewer"]
        auth = RunAuth(recording.parent / f"{recording.stem}.auth", nodes)
        secure = {"auth": auth.router_auth(), "acl": access_control(keys, nodes)}
    local_ep: str | None = None  # where the run's own nodes connect, if not the listen endpoint
    try:
        if listen is not None and listen.startswith("tls/"):
            from platoon.io.tls import make_run_pki, router_tls

            if tls_dir is None:
                host = listen[len("tls/") :].rsplit(":", 1)[0].strip("[]")
                where = auth.folder if auth is not None else recording.parent / f"{recording.stem}.auth"
                tls_dir = make_run_pki(where, host, list(external))["router"]
            secure["tls"] = router_tls(tls_dir)
            local_ep = f"tcp/127.0.0.1:{free_port()}"
            secure["also"] = [local_ep]
        router, endpoint = _open_router(listen, **secure)
    except BaseException:
        if auth is not None:
            auth.remove()
        _stop_logging(handler)
        raise
    log.info("run %s: router on %s", run, endpoint)
    if on_router is not None:
        on_router(endpoint)
    common = [
        "--run",
        run,
        "--config",
        str(resolve_config(config_path).resolve()),
        "--connect",
        local_ep or endpoint,
        "--log-level",
        log_level,
    ]
    for o in overrides:
        common += ["--set", o]
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    env["PLATOON_LAUNCHER_PID"] = str(os.getpid())  # a node ends when this process dies
    if auth is not None:
        env["PLATOON_AUTH"] = str(auth.folder)  # the folder's path, never a password
    procs: dict[str, subprocess.Popen] = {}
    result = LaunchResult(run, recording, endpoint=endpoint)
    t0 = time.monotonic()
    grace = 10.0
    clock = router.declare_subscriber(keys.clock, _fifo())
    done = router.declare_subscriber(keys.done, _fifo())
    viewer = router.declare_subscriber(keys.viewer, _fifo())
    try:
        plan = [
            ("recorder", ["recorder", *common, "--record", str(recording)]),
            ("camera", ["camera", *common]),
            ("leader", ["leader", *common]),
        ]
        if foxglove is not None:
            plan.append(("viewer", ["viewer", *common, "--foxglove", foxglove]))
        respawn = {"leader": plan[-1][1]}
        respawn.update(
            {
                f"controller-f{k}": ["controller", *common, "--robot", f"f{k}"]
                for k in range(1, cfg.platoon.followers + 1)
            }
        )
        local = [k for k in range(1, cfg.platoon.followers + 1) if f"controller-f{k}" not in external]
        warm = _warm_kernels(env, log_dir) if local and cfg.mpc.backend in ("enumeration", "brute") else None
        if warm is not None:
            procs["compile"] = warm  # reaped with the rest if anything fails meanwhile
        for name, args in plan:
            if name not in external:
                procs[name] = _spawn(name, args, env, log_dir)
        if warm is not None:
            log.info("compiling the solver's kernels (first run on this machine)")
            warm.wait()
            del procs["compile"]
        # Controllers, run.controllers_per_process to a process; every name of a group maps
        # to the group's process, so a group that dies is reported (and restarted) by name.
        per = cfg.run.controllers_per_process or auto_grouping(cfg.platoon.followers)
        for i in range(0, len(local), per):
            group = local[i : i + per]
            names = [f"controller-f{k}" for k in group]
            label = names[0] if len(group) == 1 else f"controllers-f{group[0]}-f{group[-1]}"
            proc = _spawn(
                label, ["controller", *common, "--robot", ",".join(f"f{k}" for k in group)], env, log_dir
            )
            for name in names:
                procs[name] = proc
        procs["world"] = _spawn("world", ["world", *common], env, log_dir)
        if on_spawn is not None:
            on_spawn(dict(procs))
        restart = partial(_respawn, respawn, env, log_dir)
        _Supervisor(
            cfg,
            procs,
            router,
            keys,
            clock,
            done,
            result,
            on_tick,
            restart,
            external,
            on_waiting,
            viewer,
            on_viewer,
        ).watch()
    except KeyboardInterrupt:
        # Ctrl-C or SIGTERM, at any point (nodes still starting included): the world brakes
        # every robot and ends the run, the recorder finishes the file, the rest are ended;
        # the caller exits 130.  A second signal must not cut this short.
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                signal.signal(sig, signal.SIG_IGN)
            except ValueError:  # not the main thread: nothing to protect
                pass
        result.interrupted = True
        router.put(keys.stop, encode({"reason": "interrupted"}))
        if "world" in procs:
            try:
                procs["world"].wait(timeout=1.5)
            except subprocess.TimeoutExpired:
                pass
        grace = 1.0
    except BaseException:
        grace = 1.0  # anything else: end the nodes quickly
        raise
    finally:
        _end(procs, grace=grace)
        result.returncodes = {n: p.returncode for n, p in procs.items()}
        for sub in (clock, done, viewer):
            sub.undeclare()
        router.close()
        if auth is not None:
            auth.remove()
        result.wall_time = time.monotonic() - t0
        log.info("run %s over in %.2f s: %s", run, result.wall_time, result.done)
        _stop_logging(handler)
    return result


def _log_to(path: Path, level: str) -> logging.Handler:
    """Send the launcher's log to ``path`` (the run's log folder) for the run's duration."""
    handler = logging.FileHandler(path)
    handler.setFormatter(logging.Formatter("%(asctime)s %(name)s %(levelname)s: %(message)s"))
    handler.setLevel(level)
    log.addHandler(handler)
    log.setLevel(level)
    return handler


def _stop_logging(handler: logging.Handler) -> None:
    log.removeHandler(handler)
    handler.close()


def _respawn(
    respawn: dict[str, list[str]], env: dict[str, str], log_dir: Path, name: str
) -> subprocess.Popen:
    """Start node ``name`` (a controller or the leader) again, joining the run under way."""
    return _spawn(name, [*respawn[name], "--join"], env, log_dir)


@dataclass
class _Supervisor:
    """Watches a run until the world says done or a node dies, acting on ``run.on_failure``.

    Local nodes are watched by their process (an exit is seen within milliseconds), nodes
    started elsewhere by their liveliness token (its loss is seen as soon as Zenoh drops it).
    """

    cfg: Config
    procs: dict[str, subprocess.Popen]
    router: zenoh.Session
    keys: Keys
    clock: zenoh.Subscriber
    done: zenoh.Subscriber
    result: LaunchResult
    on_tick: Callable[[float], None] | None
    restart: Callable[[str], subprocess.Popen]
    external: tuple[str, ...]
    on_waiting: Callable[[list[str]], None] | None = None
    viewer: zenoh.Subscriber | None = None
    on_viewer: Callable[[str], None] | None = None

    def watch(self) -> None:
        """Supervise until the run is over."""
        alive = self.router.liveliness().declare_subscriber(self.keys.alive("*"), _fifo(), history=True)
        try:
            self._loop(alive, self.keys.alive(""), set())
        finally:
            alive.undeclare()

    def _loop(self, alive: zenoh.Subscriber, prefix: str, gone: set[str]) -> None:
        cfg, procs, router, keys, result = self.cfg, self.procs, self.router, self.keys, self.result
        clock, done, on_tick, external = self.clock, self.done, self.on_tick, self.external
        DELETE = zenoh.SampleKind.DELETE
        up: set[str] = set()
        waiting_for: list[str] | None = None
        gone_since: dict[str, float] = {}
        while result.done is None:
            while (s := alive.try_recv()) is not None:
                name = str(s.key_expr)[len(prefix) :]
                if s.kind == DELETE:
                    up.discard(name)
                    if name in external:
                        gone_since.setdefault(name, time.monotonic())
                else:
                    up.add(name)
                    gone_since.pop(name, None)
            # An external node ends as soon as the world says done, and its token can go before
            # that done reaches us: it counts as lost only if no done follows within a moment.
            now = time.monotonic()
            gone.update(n for n, t in gone_since.items() if now - t > 0.5)
            if _take_done(done, result):
                break
            while (s := clock.try_recv()) is not None:
                msg = parse(s.payload.to_bytes(), "clock")
                if msg is not None:
                    result.ticks += 0 if msg.get("final") else 1
                    if on_tick is not None:
                        on_tick(msg["t"])
            while self.viewer is not None and (s := self.viewer.try_recv()) is not None:
                msg = parse(s.payload.to_bytes(), "viewer")
                if msg is not None and self.on_viewer is not None:
                    self.on_viewer(msg["url"])
            if self.on_waiting is not None and result.ticks == 0:
                missing = [n for n in node_names(cfg.platoon.followers) if n not in up]
                if missing != waiting_for:
                    waiting_for = missing
                    self.on_waiting(missing)
            failed = [n for n, p in procs.items() if p.poll() not in (None, 0)] + sorted(gone)
            for n in failed:
                if n not in result.seen_failing:
                    log.warning("node %s failed (on_failure = %s)", n, cfg.run.on_failure)
                    result.seen_failing[n] = time.monotonic()
            if (
                failed
                and cfg.run.on_failure == "restart"
                and procs["world"].poll() is None
                and all(n.startswith(("controller-", "leader")) and n not in external for n in failed)
            ):
                for n in failed:
                    result.restarted.append(n)
                    procs[n] = self.restart(n)
                failed = []
            elif failed and cfg.run.on_failure == "brake" and not {"world", "recorder"} & set(failed):
                # The world's watchdog brakes the robot that lost its controller; go on.
                for n in failed:
                    if n not in result.failed:
                        result.failed.append(n)
                failed = []
            elif failed and procs["world"].poll() is None:
                # Stop: the world brakes every robot and ends the run; the recording is finished.
                result.failed = failed
                router.put(keys.stop, encode({"reason": f"node {', '.join(failed)} died"}))
                try:
                    procs["world"].wait(timeout=10)
                except subprocess.TimeoutExpired:
                    log.warning("the world did not end within 10 s of the stop request: ending it")
            if failed or procs["world"].poll() is not None:
                time.sleep(0.2)  # a done message may still be in flight
                _take_done(done, result)
                break
            time.sleep(0.005)


def _take_done(done, result: LaunchResult) -> bool:
    """Take the world's done message if it has come; anything else on the key is skipped."""
    while result.done is None and (sample := done.try_recv()) is not None:
        result.done = parse(sample.payload.to_bytes(), "done")
    return result.done is not None


def _fifo() -> zenoh.handlers.FifoChannel:
    return zenoh.handlers.FifoChannel(1 << 16)
