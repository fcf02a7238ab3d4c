"""The one-process engine: every node of a run's graph as a task of this process, on an in-process bus.

``run.engine = "local"`` (``platoon run --engine local``) runs the same nodes as the processes
engine, with the same code (:func:`agents.nodes.serve` of each kind), in one process: each node
a task of a deterministic scheduler (:class:`platoon.runtime.local.Hub`), its bus an in-process
one that refuses any key its node of the graph does not declare.  For a config and a seed it
records the same bytes, channel by channel, as the processes engine, but for what is machine time.

Driven tick by tick (:meth:`LocalEngine.reset`, :meth:`LocalEngine.step`), one follower's
decision comes from the caller: the run stops at each of its decisions and hands over the
:class:`~platoon.control.protocol.Observation` its controller node would give its controller.

Faults, as the processes engine's (README, "Faults and shutdown"): a node that raises, returns
before the run's end, or returns non-zero fails; ``run.on_failure`` then stops the run, brakes
the node's robots, or builds the node again (it joins the tick the world waits on), at most
``run.max_restarts`` times.  A node whose call has not returned for ``run.stall_timeout`` is
interrupted by a watchdog and has failed the same way.  Ctrl-C and SIGTERM stop the run as on the
processes engine (the robots braked, the recording finished, exit 130).
"""

from __future__ import annotations

import gc
import logging
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import greenlet

from agents.common import NodeContext, Waits
from agents.local_process import LogTo, RunLog, Signals
from agents.nodes import serve
from platoon.config import Config
from platoon.control.protocol import Decision, Observation
from platoon.control.registry import build as build_controller
from platoon.control.registry import check_plugins
from platoon.errors import UsageError
from platoon.io.graph import NodeSpec, run_graph
from platoon.io.messages import Keys, encode, parse
from platoon.io.recording import Recording
from platoon.problem.chain import robot_names
from platoon.runtime.local import Hub, LocalBus, LocalRouter, Task
from platoon.runtime.paths import RunPaths, new_run_id
from platoon.runtime.supervisor import LaunchResult, stall_allowance
from platoon.runtime.watchdog import NodeHung, Watchdog

__all__ = ["LocalEngine", "check_local", "run_local"]

log = logging.getLogger("agents.local")

#: Messages the recorder may leave waiting before it is run (about 20 MB of a run's messages).
BACKLOG = 200_000
#: ... and when its file is written by a process of its own, as soon as there is a batch for it
#: (a few ticks of a long chain's messages: that process then keeps pace with the run).
BACKLOG_APART = 2_000


def check_local(cfg: Config) -> None:
    """What the one-process engine cannot run: :class:`UsageError`, one line naming the key."""
    if cfg.faults:
        raise UsageError(
            'faults ([[faults]], --fault) need run.engine = "processes" (--engine processes): '
            "they are signals to a node's process and its own messages"
        )
    driven = [r for r in robot_names(cfg.platoon.followers)[1:] if cfg.for_robot(r).controller.kind == "ros2"]
    if driven:
        raise UsageError(
            f'robots.{driven[0]}.controller.kind = "ros2" needs run.engine = "processes" '
            "(--engine processes): its commands come from ROS 2 through the run's Zenoh router"
        )
    if cfg.run.ros2 >= 0:
        raise UsageError(
            'run.ros2 (--ros2) needs run.engine = "processes" (--engine processes): '
            "ROS 2 tools reach a run through its Zenoh router, and the local engine has none"
        )
    if cfg.run.clock != "lockstep":
        raise UsageError(
            f'run.clock = "{cfg.run.clock}" needs run.engine = "processes" (--engine processes): '
            "the local engine is lockstep only"
        )


class _Driven:
    """The controller of the follower the caller decides for: each ``decide`` asks the driver."""

    def __init__(self, hub: Hub) -> None:
        self.hub = hub

    def decide(self, obs: Observation) -> Decision:
        answer = self.hub.ask(obs)
        if not isinstance(answer, Decision):
            raise TypeError(f"step() needs a Decision, got {type(answer).__name__}")
        return answer


class LocalEngine:
    """One run of ``cfg`` with every node in this process (see the module docstring).

    Parameters
    ----------
    cfg : Config
    run_id : str, optional
        The run's id (default: a new one per run).
    record : Path, None or False
        The MCAP file (None: ``recordings/<run>.mcap``; False: no file, the run kept in memory).
    foxglove : str, optional
        ``HOST:PORT``: a viewer node serving the run to Foxglove there (port 0: any free one).
    drive : str, optional
        The follower whose decisions the caller makes (:meth:`reset`, :meth:`step`).
    on_tick, on_viewer : callable, optional
        Called with each clock tick's sim time; with the viewer's ``ws://`` address.
    log_level : str
        Threshold of the run's log, ``<run>.logs/local.log`` beside its recording (no log
        without a recording file).
    timeout : float, optional
        Wall seconds after which the run is stopped (as Ctrl-C stops it): ``timed_out``.
    logs : Path, optional
        The run's log folder (default: beside its recording; none without one).
    watch : mapping of str to callable, optional
        Key (below the run's root, e.g. ``"world/poses"``) -> called with each payload put there,
        as it is put (what an environment reads of the run's ground truth).
    write_apart : bool
        The recording's file written by a process of its own (:mod:`agents.writer`),
        fed as the run goes: its work (the Foxglove scene, zstd) on another core, the same bytes.
        What ``platoon run`` and ``platoon demo`` do on a machine of more than one core; not
        worth a process where the cores are taken (a sweep's workers).
    """

    def __init__(
        self,
        cfg: Config,
        *,
        run_id: str | None = None,
        record: Path | None | bool = None,
        foxglove: str | None = None,
        drive: str | tuple[str, ...] | None = None,
        on_tick: Callable[[float], None] | None = None,
        on_viewer: Callable[[str], None] | None = None,
        log_level: str = "INFO",
        timeout: float | None = None,
        logs: Path | None = None,
        watch: Mapping[str, Callable[[bytes], None]] | None = None,
        write_apart: bool = False,
    ) -> None:
        check_plugins(cfg)
        self.watch = dict(watch or {})
        check_local(cfg)
        self.log_level, self.timeout, self.logs = log_level, timeout, logs
        self.write_apart = write_apart
        self.cfg, self.run_id, self.record, self.foxglove = cfg, run_id, record, foxglove
        #: the followers the caller decides for: one (reset/step) or several (reset_all/step_all)
        self.drives = (drive,) if isinstance(drive, str) else tuple(drive or ())
        self.drive = drive if isinstance(drive, str) else None
        self.on_tick, self.on_viewer = on_tick, on_viewer
        for robot in self.drives:
            if robot not in [f"f{k}" for k in range(1, cfg.platoon.followers + 1)]:
                raise ValueError(f"drive: {robot!r} is not a follower of this run")
        self._pending: dict[str, tuple[Any, Observation]] = {}
        self.result: LaunchResult | None = None
        #: the run as its recording reads back, held in memory (for its summary; None when its
        #: file is written apart: that process holds it)
        self.kept: Recording | None = None
        self._state: tuple[str, Any, Any] | None = None
        self._interrupted = False

    # ------------------------------------------------------------------ building a run
    def _build(self, seed: int | None) -> None:
        cfg = self.cfg if seed is None else self.cfg.replace("sim.seed", seed, source="seed")
        run = self.run_id or new_run_id()
        self.keys = keys = Keys(run)
        self.graph = graph = run_graph(cfg, keys, viewer=self.foxglove is not None)
        self.run_cfg = cfg
        self.hub = hub = Hub()
        self.router = LocalRouter(hub, graph, log=self._saw)
        self.launcher = self.router.bus("launcher")
        self.buses: dict[str, LocalBus] = {}
        given = self.record if isinstance(self.record, Path) else None
        file = None if self.record is False else RunPaths.of(run, given).recording
        # What the recorder writes, held here; with its file written apart, that process holds
        # the run and writes its summary (an earlier run's of this id is not this one's).
        self._held = Recording(file or Path(f"{run}.mcap"))
        self._apart = self.write_apart and file is not None
        if file is not None and self._apart:
            RunPaths(file).summary.unlink(missing_ok=True)
        self.kept = None if self._apart else self._held
        self.result = LaunchResult(run, file or Path(""), engine="local", kept=self.kept)
        self.restarts: dict[str, int] = {}
        self.tick, self.final, self.handled = -1, False, set[str]()
        self.driven = _Driven(hub) if self.drives else None
        hub.on_end, hub.between = self._ended, self._between
        self._file = file
        # Compared with every key put (tens of thousands a run): made once.
        self._watched: dict[str, Callable[[bytes], None]] = {
            keys.clock: self._clock, keys.done: self._done, keys.viewer: self._viewer,
        }  # fmt: skip
        self._watched[keys.events] = self._event
        for suffix, fn in self.watch.items():  # the caller's, beside (after) the engine's own
            key = f"{keys.root}/{suffix}"
            mine = self._watched.get(key)
            self._watched[key] = fn if mine is None else _both(mine, fn)
        for spec in graph.nodes:  # a node that fails on purpose says why on its own key
            self._watched[keys.node(spec.name)] = self._said
        self._progress, self._waiting = time.monotonic(), dict[str, Any]()
        self._allowance = stall_allowance(cfg)
        # Each controller's decide has its controller.step_timeout (the watchdog's, made per step)
        self._steps = {
            n.name: cfg.for_robot(n.robots[0]).controller.step_timeout
            for n in graph.nodes
            if n.kind == "controller"
        }
        self._backlog: Any = None  # the recorder's subscription, once it has one
        self._unheard: str | None = None  # a stop asked for before the run's first tick
        _preload(cfg)  # the solver's kernels loaded once, before any node's first step
        _freeze_once()
        for spec in graph.nodes:
            self._spawn(spec, joining=False)

    def _context(self, spec: NodeSpec, joining: bool) -> NodeContext:
        hub = self.hub
        driven: dict[str, Any] = {}
        if self.driven is not None:
            driven = {r: self.driven for r in spec.robots if r in self.drives}
        ctx = NodeContext(
            self.run_cfg,
            self.keys.run,
            "local",
            spec.robots[0] if spec.kind == "controller" else None,
            joining=joining,
            agreed=True,
            command=f"platoon run --engine local ({spec.name})",
            record=self._file,
            foxglove=self.foxglove or "127.0.0.1:0",
            open_bus=self._bus,
            waits=Waits(sleep=lambda s: hub.idle(), settled=lambda since: hub.stalled),
            keep=self._held,
            apart=self._apart,
            controllers=driven,
        )
        return ctx

    def _bus(self, name: str) -> LocalBus:
        bus = self.buses[name] = self.router.bus(name)
        return bus

    def _spawn(self, spec: NodeSpec, joining: bool) -> Task:
        ctx = self._context(spec, joining)
        return self.hub.spawn(spec.name, lambda: serve(spec.kind, ctx))

    # ------------------------------------------------------------------ what the run says
    def _saw(self, key: str, payload: bytes, by: str) -> None:
        """Every put: the clock (progress), the world's done, the viewer's address."""
        watch = self._watched.get(key)
        if watch is not None:
            watch(payload)

    def _clock(self, payload: bytes) -> None:
        res, msg = self.result, parse(payload, "clock")
        if res is None or msg is None:
            return
        if msg.get("final"):
            self.final = True
            return
        self._progress = time.monotonic()
        if res.first_tick_at is None:
            res.first_tick_at = self._progress
        res.ticks += 1
        self.tick = max(self.tick, msg["tick"])
        if self.on_tick is not None:
            self.on_tick(msg["t"])

    def _done(self, payload: bytes) -> None:
        res = self.result
        if res is None or res.done is not None:
            return
        res.done = parse(payload, "done")
        res.done_at = time.monotonic()
        failed = (res.done or {}).get("failed")
        if isinstance(failed, list) and not res.failed:
            robots = {r for n in self.graph.nodes for r in n.robots}
            res.failed = [self.graph.of_robot(n) if n in robots else n for n in failed]

    def _said(self, payload: bytes) -> None:
        msg = parse(payload, "node")
        if msg is not None and isinstance(msg.get("error"), str) and self.result is not None:
            self.result.errors[msg["node"]] = msg["error"]

    def _event(self, payload: bytes) -> None:
        msg = parse(payload, "event")
        if msg is not None and msg["kind"] == "waiting":
            self._waiting = msg

    def _stalled(self) -> None:
        """No tick for the stall allowance while every node lives: whom the world waits for failed."""
        res = self.result
        if res is None or res.first_tick_at is None or res.done is not None or self.final:
            return
        if time.monotonic() - self._progress <= self._allowance:
            return
        self._progress = time.monotonic()
        robots: list[str] = self._waiting.get("robots", []) if self._waiting.get("tick") == self.tick else []
        for name in dict.fromkeys(self.graph.of_robot(r) for r in robots) if robots else ["world"]:
            self._failed(name, "hung")

    def _viewer(self, payload: bytes) -> None:
        msg = parse(payload, "viewer")
        if msg is not None and self.on_viewer is not None:
            self.on_viewer(msg["url"])

    def _between(self) -> None:
        """Between two tasks: a signal, or the run's time limit, asks the run to stop (once).

        The recorder runs when nothing else can (in a lockstep run: at the end): it is woken
        sooner when what it has not taken yet reaches :data:`BACKLOG` messages
        (:data:`BACKLOG_APART` when a process of its own writes its file).
        """
        res = self.result
        if self._backlog is None and "recorder" in self.buses and self.buses["recorder"].subscriptions:
            self._backlog = self.buses["recorder"].subscriptions[0]
        wake = BACKLOG_APART if self._apart else BACKLOG
        if self._backlog is not None and len(self._backlog.samples) > wake:
            self.hub.wake(next(t for t in self.hub.tasks if t.name == "recorder" and not t.done))
        if self._unheard is not None and res is not None and res.first_tick_at is not None:
            reason, self._unheard = self._unheard, None
            self._request_stop(reason)  # asked before the world listened: once more, now it does
        if res is None or res.interrupted or res.timed_out:
            return
        self._stalled()
        if self._interrupted:
            res.interrupted = True
            self._request_stop("interrupted")
        elif self.timeout is not None and time.monotonic() - res.started > self.timeout:
            res.timed_out, res.reason = True, f"no result within {self.timeout:g} s"
            self._request_stop(res.reason)

    # ------------------------------------------------------------------ faults
    def _ended(self, task: Task) -> None:
        """A task ended: its code, and ``run.on_failure`` if it failed."""
        res = self.result
        assert res is not None
        code = task.code if isinstance(task.code, int) else 1
        if isinstance(task.error, KeyboardInterrupt):
            self._interrupted = True
            code = 130
        elif task.error is not None:
            log.error("node %s failed: %r", task.name, task.error)
            code = 1
        res.returncodes[task.name] = code
        if task.name == "world" or res.done is not None or task.name in self.handled:
            return
        if code == 0 and self.final:
            return  # ended with the run, as it should
        why = "hung" if isinstance(task.error, NodeHung) else ("exited 0" if code == 0 else f"exited {code}")
        self._failed(task.name, why)

    def _failed(self, name: str, why: str) -> None:
        cfg, res = self.cfg.run, self.result
        assert res is not None
        log.warning("node %s failed (%s; on_failure = %s)", name, why, cfg.on_failure)
        res.seen_failing.setdefault(name, time.monotonic())
        spec = self.graph.node(name)
        restarted = ""
        if cfg.on_failure == "restart" and spec.spare:
            n = self.restarts.get(name, 0)
            if n < cfg.max_restarts:
                self.restarts[name] = n + 1
                res.restarted.append(name)
                log.info("restarting %s (restart %d of %d)", name, n + 1, cfg.max_restarts)
                self._spawn(spec, joining=True)
                return
            restarted = f" (restarted {n} times)"
        if cfg.on_failure == "brake" and spec.spare:
            self.handled.add(name)
            res.failed.append(name)
            if spec.kind == "radio":  # its listeners stop waiting for it and fall back
                t = round(max(self.tick, 0) * self.cfg.mpc.Ts, 9)
                gone = {"t": t, "tick": max(self.tick, 0), "plans": {}, "gone": True}
                self.launcher.put(self.keys.radio_ready, encode(gone))
            if spec.robots:
                reason = f"node {name} died"
                self.launcher.put(self.keys.brake, encode({"robots": list(spec.robots), "reason": reason}))
            return
        res.failed = [name]
        res.reason = f"node {name} {'hung' if why == 'hung' else 'died'}{restarted}"
        self._request_stop(res.reason)

    def _request_stop(self, reason: str) -> None:
        """Ask the world to brake every robot and end the run (or end it in its place)."""
        world = next((t for t in self.hub.tasks if t.name == "world"), None)
        if world is not None and not world.done:
            self.launcher.put(self.keys.stop, encode({"reason": reason}))
            if self.result is not None and self.result.first_tick_at is None:
                self._unheard = reason  # the world may not listen yet (it does by its first tick)
        elif self.result is not None and self.result.done is None:
            self._end_for_the_world(reason)

    def _end_for_the_world(self, reason: str) -> None:
        """The world is gone without its done: a final tick and a done, as its ``finish`` would."""
        tick = self.tick + 1
        final = {"t": round(tick * self.cfg.mpc.Ts, 9), "tick": tick, "final": True}
        self.launcher.put(self.keys.clock, encode(final))
        self.launcher.put(self.keys.camera_ready, encode({**final, "frames": {}}))
        if self.cfg.listening():
            self.launcher.put(self.keys.radio_ready, encode({**final, "plans": {}}))
        done = {"t": final["t"], "tick": tick, "reason": reason, "failed": ["world"]}
        self.launcher.put(self.keys.done, encode(done))

    def _abandon(self, name: str) -> None:
        """From the watchdog's thread: a task stuck where nothing reaches it; finish and end here.

        The run's thread is stuck in that task, so nothing else of the run moves: the recording
        gets what the recorder had not taken yet and the run's end, and is finished from here.
        """
        import os
        import sys

        line = f"node {name} hung (no return for {self.cfg.run.stall_timeout:g} s): run ended"
        try:
            self._end_for_the_world(f"node {name} hung")
            writer = self._held.writer
            recorder = self.buses.get("recorder")
            if writer is not None and recorder is not None:
                for sub in recorder.subscriptions:
                    while (sample := sub.try_recv()) is not None:
                        writer.write(sample[0], sample[1], parse(sample[1], "done"))
                writer.finish()
        finally:
            print(f"error: {line}", file=sys.stderr, flush=True)
            os._exit(1)

    # ------------------------------------------------------------------ running
    def _go(self, state: tuple[str, Any, Any]) -> Observation | None:
        """Run until the driven follower decides (its observation) or the run is over (None)."""
        res = self.result
        assert res is not None
        for stop in (self._request_stop, self._end_for_the_world, None):
            while state[0] == "asked":
                self._state = state
                return state[2]
            if res.done is not None or not self.hub.alive() or stop is None:
                break
            # Nothing can go on, and the world has not ended: a stall.  Ended as the world would
            # end it, else in its place.
            stuck = [t.name for t in self.hub.alive()]
            log.error("no node can go on: %s", ", ".join(stuck))
            if not res.failed:
                res.failed, res.reason = stuck, f"stalled: waiting for {', '.join(stuck)}"
            stop(res.reason)
            state = self.hub.run()
        self._finish()
        return None

    def _finish(self) -> None:
        """The run is over: nodes that did not end with it are ended (hung), the result filled."""
        res = self.result
        assert res is not None
        left = self.hub.alive()
        here = greenlet.getcurrent()
        for task in left:  # unwound here (their buses closed, the recorder's file finished)
            task.glet.parent = here
            task.glet.throw()
        if left and res.done is not None and not res.interrupted and not res.failed:
            res.hung = [t.name for t in left]
            res.failed = list(res.hung)
        res.ended_at = time.monotonic()
        res.wall_time = res.ended_at - res.started
        self._state = None

    def run(self) -> LaunchResult:
        """Run to the end (no follower driven); returns how it went."""
        if self.drives:
            raise ValueError("a driven run goes with reset() and step()")
        self._build(None)
        with self._logging(), self._signals(), self._watchdog():
            self._go(self.hub.run())
        assert self.result is not None
        return self.result

    def _logging(self):
        """The run's log (``<run>.logs/local.log``) for as long as it runs (none without a folder)."""
        import contextlib

        folder = self.logs if self.logs is not None else RunPaths(self._file).logs if self._file else None
        if folder is None:
            return contextlib.nullcontext()
        return LogTo(folder / "local.log", self.log_level)

    def reset(self, seed: int | None = None) -> Observation | None:
        """A new run (with ``seed``, else the config's): the driven follower's first observation."""
        if self._state is not None:
            self.close()
        self._build(seed)
        with self._watchdog():
            return self._go(self.hub.run())

    def step(self, decision: Decision) -> Observation | None:
        """The driven follower's ``decision`` for the last observation; its next one (None: the end)."""
        if self._state is None:
            raise RuntimeError("step() before reset(), or after the run's end")
        _, task, _ = self._state
        with self._watchdog():
            return self._go(self.hub.answer(task, decision))

    # ------------------------------------------------------------------ several driven followers
    def reset_all(self, seed: int | None = None) -> dict[str, Observation]:
        """A new run with several driven followers: each one's first observation, by robot."""
        if self._state is not None or self._pending:
            self.close()
        self._build(seed)
        with self._watchdog():
            return self._gather(self.hub.run())

    def step_all(self, decisions: dict[str, Decision]) -> dict[str, Observation]:
        """Every driven follower's decision of this tick; their next observations (empty: the end).

        A follower whose node has ended (braked, or the run's end) is no longer asked.
        """
        if not self._pending:
            raise RuntimeError("step_all() before reset_all(), or after the run's end")
        pending, self._pending = self._pending, {}
        with self._watchdog():
            state = self.hub.answer_all({task: decisions[robot] for robot, (task, _) in pending.items()})
            return self._gather(state)

    def _gather(self, state: tuple[str, Any, Any], asked: dict | None = None) -> dict[str, Observation]:
        """Run until every driven follower still running has asked (a tick's worth), or the end."""
        asked = dict(asked or {})
        while True:
            while state[0] == "asked":
                asked[state[2].robot] = (state[1], state[2])
                if self._expected() <= set(asked):
                    break  # a tick's worth: the others wait for these answers
                state = self.hub.run()
            if asked:
                self._pending, self._state = asked, ("asked", None, None)
                return {r: obs for r, (_, obs) in asked.items()}
            # Nobody asks: the run's end, or a stall (_go ends it as it would a single drive's).
            if self._go(state) is None:
                return {}
            state = self._state if self._state is not None else ("idle", None, None)

    def _expected(self) -> set[str]:
        """The driven followers whose controller's node still runs (the ones to ask this tick)."""
        alive = {t.name for t in self.hub.alive()}
        return {r for r in self.drives if self.graph.of_robot(r) in alive}

    def close(self) -> None:
        """End a run under way: every node stopped where it is, the recording finished."""
        self._pending = {}
        if self._state is not None:
            self._finish()

    # ------------------------------------------------------------------ signals and hangs
    def _signals(self):
        import contextlib

        if threading.current_thread() is not threading.main_thread():
            return contextlib.nullcontext()
        return Signals(self)

    def _watchdog(self) -> Watchdog:
        handler = next((h for h in logging.getLogger("agents").handlers if isinstance(h, RunLog)), None)
        dump = handler.stream if handler is not None else None
        run = self.cfg.run
        return Watchdog(
            self.hub,
            run.stall_timeout,
            self._abandon,
            dump=dump,
            steps=self._steps,
            startup=run.startup_timeout,  # as long as a node process has to join its run
        )


def _both(first: Callable[[bytes], None], then: Callable[[bytes], None]) -> Callable[[bytes], None]:
    def both(payload: bytes) -> None:
        first(payload)
        then(payload)

    return both


def _preload(cfg: Config) -> None:
    """Build one follower's controller once: the solver's kernels are then loaded for every node."""
    if cfg.platoon.followers > 0:
        warm_up = getattr(build_controller(cfg, "f1"), "warm_up", None)
        if callable(warm_up):
            warm_up()


_FROZEN: list[bool] = []


def _freeze_once() -> None:
    """What this process has imported and loaded, out of the garbage collector's way (once).

    A full collection walks every live object (numba's, numpy's, the modules': some hundred
    thousand); frozen ones are skipped, as in a node process (:meth:`platoon.io.bus.Bus.ready`).
    Once per process: later runs' objects (a sweep's points, an environment's episodes) are
    collected as usual.
    """
    if not _FROZEN:
        gc.collect()
        gc.freeze()
        _FROZEN.append(True)


def run_local(cfg: Config, **kwargs: Any) -> LaunchResult:
    """:meth:`LocalEngine.run` of a new engine (keyword arguments: :class:`LocalEngine`'s)."""
    return LocalEngine(cfg, **kwargs).run()
