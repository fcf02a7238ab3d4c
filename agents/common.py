"""What every node gets: its config, run id, keys and a bus; and the checks every node makes."""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import random
import re
import signal
import sys
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from platoon.config import Config
from platoon.errors import PlatoonError, Stalled, UsageError
from platoon.io.messages import Keys, encode
from platoon.io.wire import config_answer, served_config
from platoon.problem.chain import follower_index, robot_names
from platoon.shipped import platoon_version

if TYPE_CHECKING:
    from platoon.io.transport import Bus

log = logging.getLogger("agents")


#: A message's sim time, from the start of its JSON (every timed message begins with it).
_T = re.compile(rb'"t":\s*(-?[0-9][0-9.eE+-]*)')


def faulty(
    put: Callable[[str, bytes], None], faults: list[Any], rng: random.Random
) -> Callable[[str, bytes], None]:
    """``put`` with the scenario's ``drop`` and ``delay`` faults of one node applied.

    A message of sim time t within a fault's span is dropped with its probability (``rng``,
    seeded by the run's seed and the node: the same drops every run), or held its ``arg`` wall
    seconds (a timer puts it then).  Messages without a time (what the node is) pass.
    """

    def send(key: str, payload: bytes) -> None:
        m = _T.search(payload, 0, 64)
        t = float(m.group(1)) if m else None
        for f in faults:
            if t is None or not f.active(t):
                continue
            if f.kind == "drop" and rng.random() < f.arg:
                return
            if f.kind == "delay":
                timer = threading.Timer(f.arg, put, (key, payload))
                timer.daemon = True
                timer.start()
                return
        put(key, payload)

    return send


def _to_log(line: str) -> None:
    """Write ``line`` to this node's log (its stderr), whatever the log level."""
    sys.stderr.write(line)
    sys.stderr.flush()


@dataclass(frozen=True)
class Waits:
    """How a node that polls (the recorder) waits: on the processes engine, by the wall clock.

    ``sleep(seconds)`` when it has nothing to do; ``settled(since)`` whether the run is quiet
    enough to end, the world's done having come at ``since`` (time.monotonic()).
    """

    sleep: Callable[[float], None] = time.sleep
    settled: Callable[[float], bool] = lambda since: time.monotonic() - since > 0.15


@dataclass
class NodeContext:
    """Inputs of a node process."""

    cfg: Config
    run: str
    endpoint: str
    robot: str | None = None
    #: the node joins a run under way (restarted): it syncs to the next tick it sees
    joining: bool = False
    #: credentials: a node's file, or the run's auth folder (one file per node name); None: none
    auth: str | None = None
    #: a folder with ca.pem, cert.pem, key.pem, for a tls/ endpoint
    tls_dir: str | None = None
    #: take the run's config from the run (started with no --config and no --set)
    adopt: bool = False
    #: whether this node's config was checked against the run's (once, on the first bus)
    agreed: bool = False
    #: the command line it was started with (provenance), e.g. ``python -m agents camera --run ID``
    command: str = ""
    #: the recorder's output (None: the run's default, recordings/<run>.mcap)
    record: Path | None = None
    #: the viewer's Foxglove server address, HOST:PORT
    foxglove: str = "127.0.0.1:8765"
    #: the one-process engine: a node's bus by its name (None: a Zenoh session of its own)
    open_bus: Callable[[str], Bus] | None = None
    #: how a polling node waits (the one-process engine waits on its scheduler)
    waits: Waits = field(default_factory=Waits)
    #: the one-process engine: a recording the recorder fills as it writes (what the run holds)
    keep: Any = None
    #: the one-process engine: the recorder's file written by a process of its own (another core)
    apart: bool = False
    #: the recorder: also hold the run and write its summary as it ends (``--summary``)
    summarize: bool = False
    #: the one-process engine: followers whose controller is given, not built from the config
    controllers: Mapping[str, Any] = field(default_factory=dict)

    @property
    def keys(self) -> Keys:
        """Key builders of the run."""
        return Keys(self.run)

    @property
    def names(self) -> list[str]:
        """Every robot of the run, leader first."""
        return robot_names(self.cfg.platoon.followers)

    def bus(self, name: str, *, timestamped: bool = False) -> Bus:
        """The bus of the node called ``name`` (its liveliness name); a context manager.

        A Zenoh session of its own (``timestamped``: its samples stamped, :func:`make_config`),
        or (the one-process engine) the engine's bus for it.
        """
        if self.open_bus is not None:
            bus = self.open_bus(name)
            bus.announce = encode(self.provenance(name))  # type: ignore[attr-defined]
            return bus
        from platoon.io.auth import read_credential
        from platoon.io.bus import ZenohBus

        cred = read_credential(self.auth, name) if self.auth else None
        tls = None
        if self.endpoint.startswith("tls/"):
            from platoon.io.tls import client_tls

            if not self.tls_dir:
                raise UsageError("--connect tls/...: give --tls-dir (ca.pem, cert.pem, key.pem)")
            tls = client_tls(self.tls_dir)
        bus = ZenohBus(self.endpoint, name, self.keys, auth=cred, tls=tls, timestamped=timestamped)
        bus.announce = encode(self.provenance(name))
        mine = [f for f in self.cfg.faults if f.node == name and f.kind in ("drop", "delay")]
        if mine:  # the scenario's drop or delay of this node's messages (issue 36)
            bus.put = faulty(bus.put, mine, random.Random(f"{self.cfg.sim.seed}-{name}"))  # type: ignore[method-assign,assignment]
        if os.environ.get("PLATOON_LAUNCHER_PID"):  # a launched node: its log is the launcher's
            bus.report = _to_log  # which checks the recording against what each node sent
        if self.joining:
            bus.after_ready = self._over_already
        if not self.agreed:
            try:
                self.agree(served_config(bus, self.keys.config))
            except BaseException:
                bus.close()
                raise
        return bus

    def provenance(self, name: str) -> dict[str, str]:
        """What the node ``name`` is, for the recording's ``nodes``: its kind, version and command.

        A controller's kind is its controller's (``controller.kind``), the leader's its profile's
        (``leader:<profile>``), any other node's its name.
        """
        info = {"node": name, "kind": name, "version": platoon_version(), "command": self.command}
        if name.startswith("controller-"):
            robot = name[len("controller-") :]
            info.update(robot=robot, kind=self.cfg.for_robot(robot).controller.kind)
            from platoon.control.registry import source_of

            try:  # a user's class: its module's file, its hash, its package (replay checks them)
                source = source_of(info["kind"])
            except PlatoonError:
                source = {}  # it does not resolve: the node fails on building it, in one line
            if info["kind"] == "policy":  # a trained policy: its file and hash
                from platoon.control.policy import policy_source

                source = policy_source(self.cfg.for_robot(robot).controller.policy)
            if source:
                info["source"] = source  # type: ignore[assignment]
        elif name == "leader":
            info.update(robot="leader", kind=f"leader:{self.cfg.leader.profile}")
        return info

    def agree(self, served: bytes | None) -> None:
        """Check this node's config against the run's, or take the run's when adopting.

        ``served`` is the launcher's answer.  A config that differs raises :class:`UsageError`
        naming the first keys that do.
        A run that serves no config (a bus of a test, a launcher of an older platoon) cannot be
        checked: a node with a config of its own goes on with it, one adopting cannot.
        """
        from platoon.config import config_differences, config_from_dict

        self.agreed = True
        answer = config_answer(served)
        if answer is None:
            if self.adopt:
                raise UsageError(f"the run {self.run} serves no config: give it with --config/--set")
            log.debug("the run serves no config: not checked")
            return
        if self.adopt:
            self.cfg = config_from_dict(answer["config"], f"the config of run {self.run}")
            if self.robot is not None:
                self.check_robots()
            return
        diff = config_differences(self.cfg.to_dict(), answer["config"])
        if diff:
            shown = "; ".join(f"{k}: node {json.dumps(a)}, run {json.dumps(b)}" for k, a, b in diff[:3])
            more = f" (and {len(diff) - 3} more)" if len(diff) > 3 else ""
            raise UsageError(f"config differs from the run's: {shown}{more}")

    def _over_already(self, bus: Bus) -> None:
        """A restarted node, subscribed and declared: if the world's done is out, end now.

        Its subscriptions went first, so a done after this is received as usual; one before it
        is what the launcher serves (a node restarted as the run ended would wait for ever).
        """
        from platoon.errors import RunOver

        if bus.fetch(self.keys.done, timeout=1.0) is not None:
            raise RunOver(f"run {self.run} is over")

    def check_robots(self) -> None:
        """A controller's ``--robot``: followers of this run only (:class:`UsageError` else)."""
        followers = self.names[1:]
        stray = [r for r in robots_of(self.robot) if r not in followers]
        if stray:
            whose = f"run {self.run}" if self.adopt else "the config given"
            raise UsageError(
                f"--robot: {', '.join(stray)} not a follower of {whose} ({', '.join(followers)})"
            )


def robots_of(spec: str | None) -> list[str]:
    """``"f1"`` or ``"f1,f2,f3"`` as a list; :class:`UsageError` for anything else."""
    robots = [r.strip() for r in (spec or "").split(",") if r.strip()]
    try:
        for r in robots:
            follower_index(r)
    except ValueError:
        robots = []
    if not robots:
        raise UsageError(f"controller needs --robot f1, f2, ... (or f1,f2,...); got {spec!r}")
    if len(set(robots)) != len(robots):
        raise UsageError(f"--robot names a follower twice: {spec!r}")
    return robots


def nice(increment: int) -> None:
    """Lower this process's priority by ``increment``, where the OS allows it."""
    try:
        os.nice(increment)
    except OSError as exc:
        log.debug("nice(%d) refused: %s", increment, exc)


#: when (time.monotonic()) this node process was sent SIGTERM, if it was (see :func:`on_sigterm`)
TERMINATED: list[float] = []

#: [s] a recorder sent SIGTERM records what has come for this long at most, then finishes its file
TERM_DRAIN = 1.5


def on_sigterm(kind: str) -> None:
    """How this node process takes SIGTERM (a service manager or a container ending every process).

    The recorder notes the time (:data:`TERMINATED`): it records what is still coming for up to
    :data:`TERM_DRAIN` seconds and then finishes its file, summary and all.  Every other node
    ends as on any exit (``SystemExit(143)``: its bus closed, its ``finally`` blocks run).
    """

    def terminate(signum: int, frame: object) -> None:
        if kind == "recorder":
            if not TERMINATED:
                TERMINATED.append(time.monotonic())
            return
        raise SystemExit(128 + signal.SIGTERM)

    signal.signal(signal.SIGTERM, terminate)


class StepTimer:
    """``timer(seconds)``: a block that raises :class:`~platoon.errors.Stalled` past ``seconds`` of wall time.

    By SIGALRM, on the main thread of a node process: the handler is installed once, here, and
    each block only arms and disarms the timer (two system calls a decision on the control
    loop).  A call in C that holds the interpreter is not interrupted: ``run.stall_timeout``
    catches that.
    """

    def __init__(self) -> None:
        self.seconds = math.inf
        signal.signal(signal.SIGALRM, self._expired)

    def _expired(self, signum: int, frame: object) -> None:
        raise Stalled(f"controller.step_timeout = {self.seconds:g} s")

    def __call__(self, seconds: float) -> StepTimer:
        """The block's limit [s]: ``with timer(seconds): ...``."""
        self.seconds = seconds
        return self

    def __enter__(self) -> None:
        if math.isfinite(self.seconds):
            signal.setitimer(signal.ITIMER_REAL, self.seconds)

    def __exit__(self, *exc: object) -> None:
        signal.setitimer(signal.ITIMER_REAL, 0)


def step_timer() -> Callable[[float], contextlib.AbstractContextManager[None]]:
    """A :class:`StepTimer` for this process; off the main thread (no signals there) one that does nothing."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        return lambda seconds: contextlib.nullcontext()
    return StepTimer()
