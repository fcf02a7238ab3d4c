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

from platoon.config import Config, config_hash
from platoon.errors import UsageError
from platoon.io.bus import free_port, open_router
from platoon.io.messages import Keys, encode, parse
from platoon.problem.chain import node_names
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
    #: nodes that did not end by themselves after the world's done, and were ended (hung)
    hung: list[str] = field(default_factory=list)
    #: why the launcher stopped the run, if it did (also in the world's done, when it had one)
    reason: str = ""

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


def _popen(argv: list[str], log_path: Path, env: dict[str, str], append: bool = False) -> subprocess.Popen:
    """A child in its own session, its output in ``log_path`` (after what is there, if ``append``)."""
    out = open(log_path, "ab" if append else "wb")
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


def _spawn(
    name: str, args: list[str], env: dict[str, str], log_dir: Path, append: bool = False
) -> subprocess.Popen:
    proc = _popen([sys.executable, "-m", "agents", *args], log_dir / f"{name}.log", env, append)
    log.debug("started %s (pid %d)", name, proc.pid)
    return proc


_WARM = "from platoon.control.mpc import HybridMPC, MPCParams; HybridMPC(MPCParams())"


def kernels_cached() -> bool:
    """Whether the solver's compiled kernels are in numba's cache beside their sources.

    Looked up without importing numba (a quarter of a second): the cache index files in the
    ``__pycache__`` folders of :mod:`platoon.solvers.kernels`, :mod:`platoon.solvers.dense` and
    :mod:`platoon.problem.compiled`.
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


def _end(procs: dict[str, subprocess.Popen], grace: float) -> list[str]:
    """End every node: ``grace`` seconds to finish on its own, then SIGTERM, then SIGKILL.

    A stopped node (SIGSTOP) can do nothing with the time given: it is killed at once.  Returns
    the names of the nodes that did not end by themselves.
    """
    ended: list[subprocess.Popen] = []
    for p in procs.values():
        if p.poll() is None and _state(p) in ("T", "t"):
            log.warning("pid %d is stopped: killed", p.pid)
            p.kill()
            ended.append(p)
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
            ended.append(p)
    for p in procs.values():
        try:
            p.wait(timeout=2.0)
        except subprocess.TimeoutExpired:
            log.warning("pid %d ignored SIGTERM: killed", p.pid)
            p.kill()
            p.wait()
    return [n for n, p in procs.items() if p in ended]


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


@dataclass(frozen=True)
class _Unit:
    """One process of a run: its label (log file, how a group is reported), its nodes, its command.

    ``names`` are the liveliness names of the nodes it runs (a controller group runs several);
    ``args`` its command line after ``python -m agents``.
    """

    label: str
    names: tuple[str, ...]
    args: tuple[str, ...]

    @property
    def robots(self) -> list[str]:
        """The robots whose commands this process sends (none for the world, camera, ...)."""
        return [
            n.removeprefix("controller-") for n in self.names if n == "leader" or n.startswith("controller-")
        ]


#: Nodes a run can start again (``on_failure = "restart"``) or do without (``"brake"``).
_SPARE = ("leader", "controller-", "controllers-", "viewer")


def _plan(
    cfg: Config, common: list[str], recording: Path, foxglove: str | None, external: tuple[str, ...]
) -> list[_Unit]:
    """The processes of a run in start order: recorder, camera, leader, viewer, controllers, world.

    Controllers go ``run.controllers_per_process`` to a process (0: one process per core); nodes
    in ``external`` are started by someone else and have none.
    """
    units = [
        _Unit("recorder", ("recorder",), ("recorder", *common, "--record", str(recording))),
        _Unit("camera", ("camera",), ("camera", *common)),
        _Unit("leader", ("leader",), ("leader", *common)),
    ]
    if foxglove is not None:
        units.append(_Unit("viewer", ("viewer",), ("viewer", *common, "--foxglove", foxglove)))
    units = [u for u in units if u.label not in external or u.label == "world"]
    followers = [k for k in range(1, cfg.platoon.followers + 1) if f"controller-f{k}" not in external]
    per = cfg.run.controllers_per_process or auto_grouping(cfg.platoon.followers)
    for i in range(0, len(followers), per):
        group = followers[i : i + per]
        names = tuple(f"controller-f{k}" for k in group)
        label = names[0] if len(group) == 1 else f"controllers-f{group[0]}-f{group[-1]}"
        robots = ",".join(f"f{k}" for k in group)
        units.append(_Unit(label, names, ("controller", *common, "--robot", robots)))
    units.append(_Unit("world", ("world",), ("world", *common)))  # the clock: always here
    return units


def _await_compile(warm: subprocess.Popen, procs: dict[str, subprocess.Popen], timeout: float) -> None:
    """Wait for the kernels' compile, but no longer than ``timeout`` [s] or until a node dies.

    A node that died meanwhile is the supervisor's to report; a compile that failed or took too
    long leaves each controller to compile for itself (slower, same answers).
    """
    deadline = time.monotonic() + timeout
    while warm.poll() is None:
        if time.monotonic() > deadline or any(p.poll() is not None for p in procs.values() if p is not warm):
            log.warning("compiling the kernels: given up waiting (they compile per controller)")
            return
        time.sleep(0.02)
    if warm.returncode != 0:
        log.warning("compiling the kernels failed (exit %s): see compile.log", warm.returncode)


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
    router = None
    subs: list = []  # the router's subscribers and queryable, undeclared at the end
    procs: dict[str, subprocess.Popen] = {}
    result = LaunchResult(run, recording)
    t0 = time.monotonic()
    grace = 10.0
    try:
        if cfg.run.secure:
            from platoon.io.auth import RunAuth, access_control

            nodes = [*node_names(cfg.platoon.followers), "world", "viewer"]
            auth = RunAuth(recording.parent / f"{recording.stem}.auth", nodes)
            secure = {"auth": auth.router_auth(), "acl": access_control(keys, nodes)}
        local_ep: str | None = None  # where the run's own nodes connect, if not the listen endpoint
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
        result.endpoint = endpoint
        log.info("run %s: router on %s", run, endpoint)
        # Declared before anything can happen, and undeclared in the finally whatever happens.
        for key in (keys.clock, keys.done, keys.viewer, keys.events, keys.camera_ready):
            subs.append(router.declare_subscriber(key, _fifo()))
        # Every node, local or remote, checks its config against this (or takes it) before it
        # declares itself: a node with another config cannot join the run unseen.
        served = encode({"config": cfg.to_dict(), "hash": config_hash(cfg)})
        answer = router.declare_queryable(keys.config, lambda query: query.reply(keys.config, served))
        # The world's done, once it came, for a node restarted as the run ended (the world may
        # be gone by then): it sees the run is over and ends.
        over = router.declare_queryable(keys.done, partial(_answer_done, result, keys.done))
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
        units = _plan(cfg, common, recording, foxglove, external)
        _start(cfg, units, procs, env, log_dir)
        if on_spawn is not None:
            on_spawn(dict(procs))
        clock, done, viewer, events, ready = subs
        subs += [answer, over]  # undeclared with the subscribers
        _Supervisor(
            cfg,
            procs,
            {u.label: u for u in units},
            router,
            keys,
            clock=clock,
            done=done,
            viewer=viewer,
            events=events,
            ready=ready,
            result=result,
            on_tick=on_tick,
            restart=partial(_respawn, env, log_dir),
            external=external,
            on_waiting=on_waiting,
            on_viewer=on_viewer,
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
        if router is not None:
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
        ended = _end(procs, grace=grace)
        result.returncodes = {n: p.returncode for n, p in procs.items()}
        if result.done is not None and not result.interrupted and not result.failed:
            # Nodes that had to be ended after the world's done (hung): the run failed with them.
            result.hung = [n for n in ended if n != "compile"]
            result.failed = list(result.hung)
        for sub in subs:
            sub.undeclare()
        if router is not None:
            router.close()
        if auth is not None:
            auth.remove()
        result.wall_time = time.monotonic() - t0
        log.info("run %s over in %.2f s: %s", run, result.wall_time, result.done)
        _stop_logging(handler)
    return result


def _start(
    cfg: Config, units: list[_Unit], procs: dict[str, subprocess.Popen], env: dict[str, str], log_dir: Path
) -> None:
    """Start every unit into ``procs`` (each node name -> its process); the kernels compiled first.

    On a fresh install the solver's kernels are compiled once in a process of their own while
    the other nodes start, before the controllers do (each would compile them otherwise).
    """
    controllers = [u for u in units if u.label.startswith(("controller-", "controllers-"))]
    solves = controllers and cfg.mpc.backend in ("enumeration", "brute")
    warm = _warm_kernels(env, log_dir) if solves else None
    if warm is not None:
        procs["compile"] = warm  # reaped with the rest if anything fails meanwhile
    for unit in units:
        if unit in controllers or unit.label == "world":
            continue
        procs.update(dict.fromkeys(unit.names, _spawn(unit.label, list(unit.args), env, log_dir)))
    if warm is not None:
        log.info("compiling the solver's kernels (first run on this machine)")
        _await_compile(warm, procs, timeout=max(120.0, cfg.run.startup_timeout))
        if warm.poll() is None:
            warm.kill()
            warm.wait()
        del procs["compile"]
    for unit in [*controllers, *(u for u in units if u.label == "world")]:
        procs.update(dict.fromkeys(unit.names, _spawn(unit.label, list(unit.args), env, log_dir)))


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


def _respawn(env: dict[str, str], log_dir: Path, unit: _Unit) -> subprocess.Popen:
    """Start ``unit`` (a controller or group, the leader, the viewer) again, joining the run."""
    return _spawn(unit.label, [*unit.args, "--join"], env, log_dir, append=True)  # the crash's log stays


def _state(proc: subprocess.Popen) -> str:
    """The process's state letter from /proc (R, S, D, T: stopped, Z, ...); "" when gone or unknown."""
    try:
        with open(f"/proc/{proc.pid}/stat", encoding="ascii") as f:
            return f.read().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return ""


def _node_of(robot: str) -> str:
    """The liveliness name of the node that commands ``robot`` (``leader``, ``controller-f2``)."""
    return robot if robot == "leader" else f"controller-{robot}"


@dataclass
class _Supervisor:
    """Watches a run until the world says done, or it fails, acting on ``run.on_failure``.

    Local nodes are watched by their process (an exit is seen within milliseconds; one stopped
    or traced for ``run.stall_timeout`` counts as hung), nodes started elsewhere by their
    liveliness token.  Restarts wait ``run.restart_backoff`` doubling each time, at most
    ``run.max_restarts`` per process; a group of controllers restarts as a group.  No tick for
    ``run.stall_timeout`` fails the run, naming the nodes whose output is missing.
    """

    cfg: Config
    procs: dict[str, subprocess.Popen]
    units: dict[str, _Unit]
    router: zenoh.Session
    keys: Keys
    clock: zenoh.Subscriber
    done: zenoh.Subscriber
    viewer: zenoh.Subscriber
    events: zenoh.Subscriber
    ready: zenoh.Subscriber
    result: LaunchResult
    on_tick: Callable[[float], None] | None
    restart: Callable[[_Unit], subprocess.Popen]
    external: tuple[str, ...]
    on_waiting: Callable[[list[str]], None] | None = None
    on_viewer: Callable[[str], None] | None = None
    #: label -> restarts so far; label -> when its next restart is due (time.monotonic())
    restarts: dict[str, int] = field(default_factory=dict)
    due: dict[str, float] = field(default_factory=dict)
    #: label -> when it was first seen exited 0, or stopped (a run's node ends only after done)
    quiet: dict[str, float] = field(default_factory=dict)
    #: units and external nodes already dealt with (braked for good)
    handled: set[str] = field(default_factory=set)
    #: units that failed by hanging (stopped for run.stall_timeout), not by exiting
    hung: set[str] = field(default_factory=set)
    progress: float = 0.0  # when the last tick came (or the run started)
    tick: int = -1  # the newest tick of the clock
    ready_tick: int = -1  # the newest tick the camera announced its frames of
    waiting: dict | None = None  # the world's newest "waiting" event
    checked: float = 0.0  # when the processes' states were last read
    final: bool = False  # whether the world's final tick has gone out
    up: set[str] = field(default_factory=set)  # nodes holding their liveliness token

    def watch(self) -> None:
        """Supervise until the run is over."""
        alive = self.router.liveliness().declare_subscriber(self.keys.alive("*"), _fifo(), history=True)
        try:
            self._loop(alive)
        finally:
            alive.undeclare()
            # The process failed, not one robot of it: a group's every node is named (the world
            # names only the robot whose command was missing).
            names = [n for label in map(self._label_of, self.result.failed) for n in self._names_of(label)]
            self.result.failed = list(dict.fromkeys(names))

    def _loop(self, alive: zenoh.Subscriber) -> None:
        prefix, result, world = self.keys.alive(""), self.result, self.procs["world"]
        up = self.up
        waiting_for: list[str] | None = None
        gone_since: dict[str, float] = {}
        self.progress = time.monotonic()
        while result.done is None:
            while (s := alive.try_recv()) is not None:
                name = str(s.key_expr)[len(prefix) :]
                if s.kind == zenoh.SampleKind.DELETE:
                    up.discard(name)
                    if name in self.external:
                        gone_since.setdefault(name, time.monotonic())
                else:
                    up.add(name)
                    gone_since.pop(name, None)
            if _take_done(self.done, result):
                break
            self._messages()
            if self.on_waiting is not None and result.ticks == 0:
                missing = [n for n in node_names(self.cfg.platoon.followers) if n not in up]
                if missing != waiting_for:
                    waiting_for = missing
                    self.on_waiting(missing)
            # An external node ends as soon as the world says done, and its token can go before
            # that done reaches us: it counts as lost only if no done follows within a moment.
            now = time.monotonic()
            gone = [n for n, t in gone_since.items() if now - t > 0.5 and n not in self.handled]
            if self._act(self._failed() + gone) or self._stalled() or world.poll() is not None:
                time.sleep(0.2)  # a done message may still be in flight
                if not _take_done(self.done, result) and world.poll() is not None:
                    self._end_for_the_world(world.returncode)
                break
            time.sleep(0.005)

    def _end_for_the_world(self, code: int, reason: str = "") -> None:
        """The world died without its done: end the run in its place, as its ``finish`` would.

        A final tick (one past the newest, which every node takes) ends the camera, the leader
        and the controllers, and a done ends the recorder, whose file is then finished.
        """
        reason = reason or f"the world exited {code} at tick {self.tick}"
        tick = self.tick + 1
        final = {"t": round(tick * self.cfg.mpc.Ts, 9), "tick": tick, "final": True}
        self.router.put(self.keys.clock, encode(final))
        self.router.put(self.keys.camera_ready, encode({**final, "frames": {}}))
        done = {"t": final["t"], "tick": tick, "reason": reason, "failed": ["world"]}
        self.router.put(self.keys.done, encode(done))
        self.result.done, self.result.failed, self.result.reason = done, ["world"], reason

    def _clock(self) -> None:
        """Take the clock's ticks: progress, and whether the final one has gone out."""
        while (s := self.clock.try_recv()) is not None:
            msg = parse(s.payload.to_bytes(), "clock")
            if msg is not None:
                if msg.get("final"):
                    self.final = True
                else:
                    self.result.ticks += 1
                    self.tick = max(self.tick, msg["tick"])
                    self.progress = time.monotonic()
                if self.on_tick is not None:
                    self.on_tick(msg["t"])

    def _messages(self) -> None:
        """Take the clock (progress), the viewer's address, the world's events and camera/ready."""
        self._clock()
        while (s := self.viewer.try_recv()) is not None:
            msg = parse(s.payload.to_bytes(), "viewer")
            if msg is not None and self.on_viewer is not None:
                self.on_viewer(msg["url"])
        while (s := self.events.try_recv()) is not None:
            msg = parse(s.payload.to_bytes(), "event")
            if msg is not None and msg["kind"] == "waiting":
                self.waiting = msg
        while (s := self.ready.try_recv()) is not None:
            msg = parse(s.payload.to_bytes(), "ready")
            if msg is not None:
                self.ready_tick = max(self.ready_tick, msg["tick"])

    def _failed(self) -> list[str]:
        """Labels of the local units that failed.

        Failed: exited non-zero, exited 0 before the world's final tick, or stayed stopped for
        ``run.stall_timeout``.
        """
        now = time.monotonic()
        look = now - self.checked > 0.5  # reading /proc of every process: twice a second
        if look:
            self.checked = now
        failed = []
        for label, unit in self.units.items():
            if label == "world" or label in self.due or label in self.handled:
                continue
            proc = self.procs[unit.names[0]]
            code = proc.poll()
            if code is None and not (look and _state(proc) in ("T", "t")):
                if look:
                    self.quiet.pop(label, None)  # running again (a SIGCONT): not hung
                continue
            if code == 0:
                # A node ends by itself only after the world's final tick, which it must have
                # seen first (so the clock, drained now, has it too): before it, a failure.
                self._clock()
                if self.final:
                    continue
            since = self.quiet.setdefault(label, now)
            if code is not None or now - since > self.cfg.run.stall_timeout:
                failed.append(label)
                if code is None:
                    self.hung.add(label)
        return failed

    def _act(self, failed: list[str], why: str = "") -> bool:
        """Apply ``run.on_failure`` to failed units (labels) and external nodes (names).

        Also starts the restarts that are due.  Returns True when the run is stopped (``why``,
        if given, is the stop's reason).
        """
        cfg, result, now = self.cfg, self.result, time.monotonic()
        stop: list[str] = []
        restarted = ""
        for label in failed:
            unit = self.units.get(label)
            names = list(unit.names) if unit is not None else [label]
            for name in names:
                if name not in result.seen_failing:
                    log.warning("node %s failed (on_failure = %s)", name, cfg.run.on_failure)
                    result.seen_failing[name] = now
            spare = label.startswith(_SPARE)
            if cfg.run.on_failure == "restart" and unit is not None and spare:
                n = self.restarts.get(label, 0)
                if n < cfg.run.max_restarts:
                    self.due[label] = now + cfg.run.restart_backoff * 2**n
                    log.info(
                        "restarting %s in %.2f s (restart %d of %d)",
                        label,
                        self.due[label] - now,
                        n + 1,
                        cfg.run.max_restarts,
                    )
                    continue
                restarted = f" (restarted {n} times)"
            elif cfg.run.on_failure == "brake" and spare:
                self._brake(label, unit, names)
                continue
            stop += names
            if label in self.hung and not why:
                why = f"node {label} hung (stopped for {cfg.run.stall_timeout:g} s)"
        for label, when in list(self.due.items()):
            if now >= when:
                self._respawn(label)
        if stop:
            self._stop(stop, why or f"node {', '.join(stop)} died{restarted}")
            return True
        return False

    def _brake(self, label: str, unit: _Unit | None, names: list[str]) -> None:
        """``on_failure = "brake"``: the unit's robots stand and the world stops waiting for them."""
        self.handled.add(label)
        self.result.failed += [n for n in names if n not in self.result.failed]
        if unit is not None and self.procs[unit.names[0]].poll() is None:
            self.procs[unit.names[0]].kill()  # hung: it cannot command anything any more
        robots = (
            unit.robots
            if unit is not None
            else [n.removeprefix("controller-") for n in names if n != "viewer"]
        )
        if robots:
            self.router.put(self.keys.brake, encode({"robots": robots, "reason": f"node {label} died"}))

    def _respawn(self, label: str) -> None:
        """Start the unit ``label`` again (its old process ended first, if hung)."""
        unit = self.units[label]
        old = self.procs[unit.names[0]]
        if old.poll() is None:
            old.kill()
            old.wait()
        del self.due[label]
        self.quiet.pop(label, None)
        self.restarts[label] = self.restarts.get(label, 0) + 1
        self.procs.update(dict.fromkeys(unit.names, self.restart(unit)))
        self.result.restarted += list(unit.names)
        self.progress = time.monotonic()  # the stall clock starts again with the new process

    def _stalled(self) -> bool:
        """Whether the run has stalled: then it is stopped, naming whom it waits for.

        Stalled: no tick for ``run.stall_timeout``, after the start-up allowance before the first.
        """
        cfg, now = self.cfg, time.monotonic()
        if self.due:
            self.progress = now  # a restart under way: the world waits for it
        allowed = cfg.run.stall_timeout + (cfg.run.startup_timeout if self.tick < 0 else 0.0)
        if now - self.progress <= allowed:
            return False
        suspects = self._suspects()
        log.error("no tick for %.1f s: waiting for %s", now - self.progress, ", ".join(suspects))
        # The nodes it waits for have failed: on_failure decides (a hung controller restarted).
        labels = list(dict.fromkeys(self._label_of(n) for n in suspects))
        self.progress = now
        return self._act(
            labels, f"no tick for {cfg.run.stall_timeout:g} s: waiting for {', '.join(suspects)}"
        )

    def _names_of(self, label: str) -> tuple[str, ...]:
        """The node names the unit ``label`` runs (the label itself for an external node)."""
        unit = self.units.get(label)
        return unit.names if unit is not None else (label,)

    def _label_of(self, name: str) -> str:
        """The label of the local unit that runs node ``name`` (the name itself otherwise)."""
        return next((label for label, u in self.units.items() if name in u.names), name)

    def _suspects(self) -> list[str]:
        """The nodes a stalled run waits for.

        Stopped processes; else the camera, if its frames of the tick are not out; else the
        robots the world said it waits for; else the world.
        """
        stopped = [n for n, p in self.procs.items() if _state(p) in ("T", "t")]
        if stopped:
            return stopped
        if self.ready_tick < self.tick:
            return ["camera"]
        if self.waiting is not None and self.waiting.get("tick") == self.tick:
            return [_node_of(r) for r in self.waiting.get("robots", [])]
        return ["world"]

    def _stop(self, names: list[str], reason: str) -> None:
        """Stop the run: the world brakes every robot and ends it; the recording is finished."""
        self.result.failed = list(names)
        self.result.reason = reason
        world = self.procs["world"]
        if world.poll() is not None:
            return
        self.router.put(self.keys.stop, encode({"reason": reason}))
        if _state(world) in ("T", "t"):
            # A stopped world cannot answer: ended, and the run ended in its place.
            world.kill()
            world.wait()
            self._end_for_the_world(world.returncode, f"stopped: {reason}")
            self.result.failed = list(names)
            return
        try:
            world.wait(timeout=10)
        except subprocess.TimeoutExpired:
            log.warning("the world did not end within 10 s of the stop request: ending it")


def _answer_done(result: LaunchResult, key: str, query: zenoh.Query) -> None:
    """Reply with the run's done message once there is one."""
    if result.done is not None:
        query.reply(key, encode(result.done))


def _take_done(done, result: LaunchResult) -> bool:
    """Take the world's done message if it has come; anything else on the key is skipped.

    The nodes a done names as failed (the world's command timeout) are the run's failed ones.
    """
    while result.done is None and (sample := done.try_recv()) is not None:
        result.done = parse(sample.payload.to_bytes(), "done")
    if result.done is not None and not result.failed:
        failed = result.done.get("failed")
        if isinstance(failed, list) and all(isinstance(n, str) for n in failed):
            result.failed = [n if n in ("camera", "world") else _node_of(n) for n in failed]
    return result.done is not None


def _fifo() -> zenoh.handlers.FifoChannel:
    return zenoh.handlers.FifoChannel(1 << 16)
