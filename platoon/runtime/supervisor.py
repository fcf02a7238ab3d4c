"""Supervising a run until the world says done or it fails, acting on ``run.on_failure``."""

from __future__ import annotations

import logging
import math
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from platoon.config import Config
from platoon.io.graph import RunGraph, Unit
from platoon.io.messages import Keys, encode, parse
from platoon.io.recording import Recording
from platoon.runtime.paths import RunPaths
from platoon.runtime.processes import Child, process_state
from platoon.runtime.router import fifo

__all__ = ["LaunchResult", "Supervisor", "outcome", "take_done"]

#: wall seconds a done may lag behind the world's exit (a loaded machine's delivery)
DONE_GRACE = 2.0

log = logging.getLogger(__name__)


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
    #: nodes whose restart was still due when the run ended (not started again: not needed)
    pending: list[str] = field(default_factory=list)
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
    #: when (time.monotonic()) the launch began, the first tick came, and the world's done came
    started: float = field(default_factory=time.monotonic)
    first_tick_at: float | None = None
    done_at: float | None = None
    #: when every node had ended (the recorder's file finished), time.monotonic()
    ended_at: float | None = None
    #: "processes" or "local" (``run.engine``)
    engine: str = "processes"
    #: the one-process engine: the run as its recording reads back, held in memory (None: read it)
    kept: Recording | None = None
    #: the run was ended for taking longer than its time limit (the one-process engine's ``timeout``)
    timed_out: bool = False
    #: key -> messages its nodes said they sent that the recording does not hold (none: {})
    unrecorded: dict[str, int] = field(default_factory=dict)
    #: node -> what it said was wrong as it failed (a controller's fault, :mod:`platoon.control.checks`)
    errors: dict[str, str] = field(default_factory=dict)

    @property
    def startup_s(self) -> float:
        """Seconds from the launch to the first tick (nan if the run never ticked)."""
        return self.first_tick_at - self.started if self.first_tick_at is not None else math.nan

    @property
    def running_s(self) -> float:
        """Seconds from the first tick to the world's done: the run's running phase (nan if none)."""
        if self.first_tick_at is None or self.done_at is None:
            return math.nan
        return self.done_at - self.first_tick_at

    @property
    def recording_s(self) -> float:
        """Seconds from the world's done to every node's end: the recording finished (nan if none)."""
        if self.done_at is None or self.ended_at is None:
            return math.nan
        return self.ended_at - self.done_at

    @property
    def missing(self) -> list[str]:
        """Nodes that had not joined when the world gave up waiting (``run.startup_timeout``)."""
        return list(self.done.get("missing", [])) if self.done is not None else []

    def figures(self, cfg: Config, metrics: dict) -> dict:
        """The run's figures as ``platoon run --json`` writes them (``metrics``: its summary)."""
        done = self.done or {}
        return {
            "run": self.run,
            "engine": self.engine,
            "recording": str(self.recording),
            "ok": self.ok,
            "ticks": self.ticks,
            "wall_time_s": self.wall_time,
            "startup_s": self.startup_s,
            "running_s": self.running_s,
            "recording_s": self.recording_s,
            "collisions": done.get("collisions", 0),
            "deadline_misses": done.get("deadline_misses", 0),
            "sim_duration_s": cfg.sim.duration,
            # the sim time the run reached: its duration, or less when a fault or a failure ended it
            "sim_reached_s": done.get("t", 0.0) if self.done is not None else 0.0,
            "followers": metrics["followers"],
            "string_stability": {
                k: v
                for k, v in metrics["string_stability"].items()
                if k in ("max_peak_ratio", "max_rms_ratio")
            },
        }

    @property
    def ok(self) -> bool:
        """Whether the run went its whole duration with no node failing."""
        return (
            self.done is not None
            and self.done.get("reason") == "duration"
            and not self.failed
            and all(c == 0 for n, c in self.returncodes.items() if n not in self.pending)
        )


@dataclass
class Supervisor:
    """Watches a run until the world says done, or it fails, acting on ``run.on_failure``.

    Local nodes are watched by their process (an exit is seen within milliseconds; one stopped
    or traced for ``run.stall_timeout`` counts as hung), nodes started elsewhere by their
    liveliness token.  Restarts wait ``run.restart_backoff`` doubling each time, at most
    ``run.max_restarts`` per process; a group of controllers restarts as a group.  No tick for
    ``run.stall_timeout`` fails the run, naming the nodes whose output is missing.
    """

    cfg: Config
    graph: RunGraph
    procs: dict[str, Child]
    units: dict[str, Unit]
    router: zenoh.Session
    keys: Keys
    clock: zenoh.Subscriber
    done: zenoh.Subscriber
    viewer: zenoh.Subscriber
    events: zenoh.Subscriber
    ready: zenoh.Subscriber
    result: LaunchResult
    on_tick: Callable[[float], None] | None
    restart: Callable[[Unit], Child]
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
    _nodes: Any = None  # the nodes' own keys (what a failing node says of itself)
    _allowance: float = 0.0  # wall seconds without a tick before the run counts as stalled

    def watch(self) -> None:
        """Supervise until the run is over."""
        alive = self.router.liveliness().declare_subscriber(self.keys.alive("*"), fifo(), history=True)
        self._nodes = self.router.declare_subscriber(self.keys.node("*"), fifo())
        self._allowance = stall_allowance(self.cfg)
        try:
            self._loop(alive)
        finally:
            alive.undeclare()
            self._said()
            self._nodes.undeclare()
            # The process failed, not one robot of it: a group's every node is named (the world
            # names only the robot whose command was missing).
            names = [n for label in map(self._label_of, self.result.failed) for n in self._names_of(label)]
            self.result.failed = list(dict.fromkeys(names))
            self._moot()

    def _loop(self, alive: zenoh.Subscriber) -> None:
        prefix, result, world = self.keys.alive(""), self.result, self.procs["world"]
        up = self.up
        needed = self.graph.needed()  # the nodes the first tick waits for, once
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
            if take_done(self.done, result, self.graph):
                self._clock()  # the last ticks' clocks may be waiting behind the done: counted too
                break
            self._messages()
            if self.on_waiting is not None and result.ticks == 0:
                missing = [n for n in needed if n not in up]
                if missing != waiting_for:
                    waiting_for = missing
                    self.on_waiting(missing)
            # An external node ends as soon as the world says done, and its token can go before
            # that done reaches us: it counts as lost only if no done follows within a moment.
            now = time.monotonic()
            gone = [n for n, t in gone_since.items() if now - t > 0.5 and n not in self.handled]
            if self._act(self._failed() + gone) or self._stalled() or world.poll() is not None:
                self._last_word(world)
                break
            time.sleep(0.005)

    def _last_word(self, world: Child) -> None:
        """The run is over or stopped: take the world's done, or end the run in its place.

        The world puts its done before it exits, but on a loaded machine the done can reach the
        router a while after the process is gone: it is waited for (``DONE_GRACE``) before the
        run counts as ended without it.  A world that exited as it was asked to stop keeps the
        stop's names and reason: the node that failed is the one to name, not the world.
        """
        result = self.result
        start = time.monotonic()
        while not take_done(self.done, result, self.graph):
            code, waited = world.poll(), time.monotonic() - start
            # A world ended by a signal said nothing: no done to wait for.
            exited = code is not None and code >= 0
            if waited > 0.2 and not (exited and waited < 0.2 + DONE_GRACE):
                break
            time.sleep(0.01)
        else:
            self._clock()  # the last ticks' clocks came before the done: seen too, as in _loop
            return
        code = world.poll()
        if code is None:
            return  # still running: a stop's wait ended it, or it goes on (brake)
        if result.reason and result.failed:
            names, reason = list(result.failed), result.reason
            self._end_for_the_world(code, f"stopped: {reason}")
            result.failed = names
        else:
            self._end_for_the_world(code)

    def _moot(self) -> None:
        """The restarts still due when the run went to its end: not made, the run needs them no more.

        Nothing waits for a viewer: a lockstep run can outpace its restart's backoff.
        """
        if self.result.done is None or self.result.done.get("reason") != "duration":
            return
        for label in self.due:
            log.info("the run ended before %s's restart was due: not started again", label)
            self.result.pending += list(self.units[label].names)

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
        self.router.put(self.keys.radio_ready, encode({**final, "plans": {}}))
        done = {"t": final["t"], "tick": tick, "reason": reason, "failed": ["world"]}
        self.router.put(self.keys.done, encode(done))
        self.result.done, self.result.failed, self.result.reason = done, ["world"], reason
        self.result.done_at = time.monotonic()

    def _clock(self) -> None:
        """Take the clock's ticks: progress, and whether the final one has gone out."""
        while (s := self.clock.try_recv()) is not None:
            msg = parse(s.payload.to_bytes(), "clock")
            if msg is not None:
                if msg.get("final"):
                    self.final = True
                else:
                    if self.result.first_tick_at is None:
                        self.result.first_tick_at = time.monotonic()
                    self.result.ticks += 1
                    self.tick = max(self.tick, msg["tick"])
                    self.progress = time.monotonic()
                if self.on_tick is not None:
                    self.on_tick(msg["t"])

    def _said(self) -> None:
        """What nodes said of themselves: a node that failed on purpose says why (``error``)."""
        while (s := self._nodes.try_recv()) is not None:
            msg = parse(s.payload.to_bytes(), "node")
            if msg is not None and isinstance(msg.get("error"), str):
                self.result.errors[msg["node"]] = msg["error"]

    def _messages(self) -> None:
        """Take the clock (progress), the viewer's address, the world's events and camera/ready."""
        self._clock()
        self._said()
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
            if code is None and not (look and process_state(proc) in ("T", "t")):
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
            spare = all(self.graph.node(n).spare for n in names if n in self.graph.names)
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

    def _brake(self, label: str, unit: Unit | None, names: list[str]) -> None:
        """``on_failure = "brake"``: the unit's robots stand and the world stops waiting for them."""
        self.handled.add(label)
        self.result.failed += [n for n in names if n not in self.result.failed]
        if unit is not None and self.procs[unit.names[0]].poll() is None:
            self.procs[unit.names[0]].kill()  # hung: it cannot command anything any more
        robots = [r for n in names for r in self.graph.node(n).robots]
        if label == "radio":  # its listeners stop waiting for it and fall back (mpc.prediction)
            gone = {"t": round(self.tick * self.cfg.mpc.Ts, 9), "tick": self.tick, "plans": {}, "gone": True}
            self.router.put(self.keys.radio_ready, encode(gone))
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
        allowed = self._allowance + (cfg.run.startup_timeout if self.tick < 0 else 0.0)
        if now - self.progress <= allowed:
            return False
        suspects = self._suspects()
        log.error("no tick for %.1f s: waiting for %s", now - self.progress, ", ".join(suspects))
        # The nodes it waits for have failed: on_failure decides (a hung controller restarted).
        labels = list(dict.fromkeys(self._label_of(n) for n in suspects))
        self.progress = now
        return self._act(labels, f"no tick for {self._allowance:g} s: waiting for {', '.join(suspects)}")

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
        stopped = [n for n, p in self.procs.items() if process_state(p) in ("T", "t")]
        if stopped:
            return stopped
        if self.ready_tick < self.tick:
            return ["camera"]
        if self.waiting is not None and self.waiting.get("tick") == self.tick:
            return [self.graph.of_robot(r) for r in self.waiting.get("robots", [])]
        return ["world"]

    def _stop(self, names: list[str], reason: str) -> None:
        """Stop the run: the world brakes every robot and ends it; the recording is finished."""
        self.result.failed = list(names)
        self.result.reason = reason
        world = self.procs["world"]
        if world.poll() is not None:
            return
        self.router.put(self.keys.stop, encode({"reason": reason}))
        if process_state(world) in ("T", "t"):
            # A stopped world cannot answer: ended, and the run ended in its place.
            world.kill()
            self._end_for_the_world(world.wait(), f"stopped: {reason}")
            self.result.failed = list(names)
            return
        try:
            world.wait(timeout=10)
        except subprocess.TimeoutExpired:
            log.warning("the world did not end within 10 s of the stop request: ending it")
            world.terminate()
            try:
                code = world.wait(timeout=2.0)
            except subprocess.TimeoutExpired:
                world.kill()
                code = world.wait()
            self._end_for_the_world(code, f"did not stop: {reason}")
            self.result.failed = list(names)


def take_done(done: zenoh.Subscriber, result: LaunchResult, graph: RunGraph) -> bool:
    """Take the world's done message if it has come; anything else on the key is skipped.

    The nodes a done names as failed (the world's command timeout) are the run's failed ones.
    """
    while result.done is None and (sample := done.try_recv()) is not None:
        result.done = parse(sample.payload.to_bytes(), "done")
        if result.done is not None:
            result.done_at = time.monotonic()
    if result.done is not None and not result.failed:
        failed = result.done.get("failed")
        if isinstance(failed, list) and all(isinstance(n, str) for n in failed):
            robots = {r for n in graph.nodes for r in n.robots}
            result.failed = [graph.of_robot(n) if n in robots else n for n in failed]
    return result.done is not None


def stall_allowance(cfg: Config) -> float:
    """Wall seconds without a tick before a run counts as stalled.

    ``run.stall_timeout``, or a controller's ``controller.step_timeout`` and 2 s if longer: its
    own limit comes first and names what was wrong.
    """
    robots = [f"f{k}" for k in range(1, cfg.platoon.followers + 1)]
    step = max((cfg.for_robot(r).controller.step_timeout for r in robots), default=0.0)
    return max(cfg.run.stall_timeout, step + 2.0)


def outcome(cfg: Config, res: LaunchResult) -> tuple[int, str]:
    """A run's exit code and its last line (empty when it went well): what ``platoon run`` says.

    0 done; 1 a node failed, was missing or hung, or the run never ticked; 124 ended for taking
    longer than its time limit (a sweep's ``--run-timeout``); 130 interrupted.  The line names
    the nodes and the reason (the world's done, the restarts, the stall).
    """
    logs = RunPaths(res.recording).logs
    said = [res.errors[n] for n in res.failed if n in res.errors]
    if said and not res.interrupted and not res.timed_out:
        how = (
            "the run went on without it to its end"
            if (res.done or {}).get("reason") == "duration"
            else "run stopped"
        )
        again = sum(res.restarted.count(n) for n in res.failed)
        how += f" (restarted {again} times)" if again else ""
        return 1, f"node {', '.join(res.failed)} failed: {'; '.join(said)}; {how}; logs in {logs}"
    if res.timed_out:
        return 124, f"run {res.run}: {res.reason}; robots braked, recording {res.recording} finished"
    if res.interrupted:
        return 130, f"interrupted: robots braked, nodes stopped, recording {res.recording} finished"
    if res.missing:
        where = f" (router at {res.endpoint})" if res.endpoint else ""  # the local engine has none
        late = f"{', '.join(res.missing)} did not join within {cfg.run.startup_timeout:g} s"
        return 1, f"{late}{where}; logs in {logs}"
    if res.done is None and res.failed:
        return 1, f"node {', '.join(res.failed)} died ({res.reason}); logs in {logs}"
    if res.done is None:
        world = res.returncodes.get("world")
        if world is not None:  # no done: the world ended without one
            return 1, f"run {res.run} failed: the world exited {world} before the run's end; logs in {logs}"
        bad = {n: c for n, c in res.returncodes.items() if c}
        return 1, f"run {res.run} failed: nodes exited {bad or res.returncodes}; logs in {logs}"
    if res.ticks == 0:
        return 1, f"run {res.run}: no tick ran ({res.done.get('reason')}); logs in {logs}"
    if res.hung:
        return 1, f"node {', '.join(res.hung)} did not end with the run: ended; logs in {logs}"
    if res.failed and res.done.get("reason") == "duration":  # on_failure = "brake"
        return 1, f"node {', '.join(res.failed)} died; the run went on without it to its end; logs in {logs}"
    if res.failed:
        return 1, f"node {', '.join(res.failed)} died ({res.done.get('reason')}); logs in {logs}"
    hits = int((res.done or {}).get("collisions", 0) or 0)
    if res.ok and hits and cfg.run.fail_on_collision:
        plural = "s" if hits != 1 else ""
        return 1, f"run {res.run}: {hits} collision{plural} (run.fail_on_collision); logs in {logs}"
    if res.unrecorded:
        lost = ", ".join(f"{k.removeprefix(f'platoon/{res.run}/')} {n}" for k, n in res.unrecorded.items())
        n = sum(res.unrecorded.values())
        return 1, f"run {res.run}: the recording lacks {n} messages its nodes sent ({lost}); logs in {logs}"
    return (0, "") if res.ok else (1, f"run {res.run} failed ({res.done.get('reason')}); logs in {logs}")
