"""Platoon benchmark: whole runs of K followers, lockstep and realtime, with their costs.

For each K and each controller grouping it launches a real run (router, one process per node,
MCAP recording), samples every node's CPU time and peak memory from ``/proc`` while it runs,
and reads the figures back from the recording:

* lockstep: launch to first tick, running time, sim-seconds per wall-second, launch to end;
* realtime: deadline misses, and the control latency — from the instant a controller starts
  its step (``step_start`` in diagnostics) to its command's arrival at the world
  (``timing/world``), through Zenoh — median and p99, plus the tick round trip (clock sent to
  the last command in).

A realtime run also has a stall probe beside it: a process at real-time priority (SCHED_FIFO,
where allowed) that sleeps 2 ms at a time and notes every oversleep.  Nothing in the run can
delay it, so what it sees is the machine itself stopping (on a VM, the hypervisor); the
figures say how many missed ticks fell in such a stall.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from platoon.analysis.metrics import summary
from platoon.config import load_config
from platoon.io.graph import auto_grouping
from platoon.io.recording import Recording, RecordingError, read_recording
from platoon.runtime.launcher import launch
from platoon.runtime.processes import Child, own_code

__all__ = [
    "RunFigures",
    "StallProbe",
    "auto_grouping",
    "in_process_running",
    "latency_figures",
    "measure_run",
    "messages_per_tick",
    "missed_in_stalls",
]


@dataclass
class RunFigures:
    """What one benchmark run measured (times in seconds unless the name says ms)."""

    followers: int
    clock: str
    controllers_per_process: int
    duration: float
    ok: bool = False
    first_tick_s: float = math.nan
    running_s: float = math.nan
    total_s: float = math.nan
    speed: float = math.nan  # sim-seconds per wall-second once running
    deadline_misses: int = 0
    latency_ms_median: float = math.nan
    latency_ms_p99: float = math.nan
    round_trip_ms_median: float = math.nan
    round_trip_ms_p99: float = math.nan
    min_gap_m: float = math.nan
    collisions: int = 0
    #: realtime: ticks with a missed command, and how many of them overlap a probe stall
    missed_ticks: int = 0
    missed_ticks_in_stalls: int = 0
    #: realtime: the stall probe's oversleeps over 10 ms, its longest [ms], and whether it ran
    #: at real-time priority (else at normal priority, and the run's own load can delay it)
    probe_stalls: int = 0
    probe_max_stall_ms: float = math.nan
    probe_realtime: bool = False
    #: process label -> (CPU seconds, peak resident MiB)
    nodes: dict[str, tuple[float, float]] = field(default_factory=dict)
    #: ticks that ran, and the messages the run's nodes published per tick (as recorded: every
    #: key of the run but the recorder's derived Foxglove channels)
    ticks: int = 0
    messages_per_tick: float = math.nan
    #: the same run on the one-process engine (the same bytes), its running phase [s], if measured
    #: (before the two engines: the old one-process loop of ``platoon demo``, no camera, no recorder)
    in_process_running_s: float = math.nan
    #: the same run on the one-process engine, launch to exit [s] (``platoon run --engine local``)
    in_process_total_s: float = math.nan

    @property
    def ratio(self) -> float:
        """The running phase over the one-process engine's (nan unless both were measured)."""
        return self.running_s / self.in_process_running_s

    def cpu_ms_per_tick(self) -> dict[str, float]:
        """CPU [ms] per tick of each kind of process (the controllers summed, the launcher apart)."""
        kinds: dict[str, float] = {}
        for label, (cpu, _) in self.nodes.items():
            kind = label.split()[0].split("-")[0] if not label.startswith("launcher") else "launcher"
            kinds[kind] = kinds.get(kind, 0.0) + cpu
        return {k: 1e3 * v / self.ticks for k, v in sorted(kinds.items())} if self.ticks else {}

    def as_dict(self) -> dict:
        """The figures as a plain dict (for JSON), the derived ones included."""
        return {**asdict(self), "ratio": self.ratio, "cpu_ms_per_tick": self.cpu_ms_per_tick()}


def messages_per_tick(rec: Recording) -> float:
    """Messages the run's nodes published per tick (derived Foxglove channels left out).

    A recording keeps each robot's pose on a channel of its own; on the wire of a run since the
    batched poses, the world sent one message per instant (one per distinct time of its
    channels) and the camera the number its last ``camera/ready`` counts.
    """
    ticks = sum(1 for m in rec.topic("clock") if not m.get("final"))
    prefix = f"platoon/{rec.run}/"
    readies = rec.topic("camera/ready")
    batched = any("batches" in m for m in readies)
    sent, instants = 0, set[int]()
    for topic in rec.messages:
        if not topic.startswith(prefix):
            continue
        parts = topic[len(prefix) :].split("/")
        if batched and len(parts) == 3 and parts[0] in ("world", "camera") and parts[2] == "pose":
            if parts[0] == "world":
                instants.update(lt for lt, _ in rec.messages.raw(topic))
            continue
        sent += len(rec.messages.raw(topic))
    if batched:
        sent += len(instants) + max(int(m.get("batches", 0)) for m in readies)
    return sent / ticks if ticks else math.nan


def in_process_running(
    followers: int, duration: float, out: Path, extra: list[str] | None = None
) -> tuple[float, float]:
    """The same run on the one-process engine: (running phase, launch to exit) [s].

    ``platoon run --engine local --json`` in a process of its own (start-up included, as the
    processes engine's), its recording beside ``out``.
    """
    cmd = [sys.executable, "-m", "platoon.commands.cli", "run", "--engine", "local"]
    cmd += ["--followers", str(followers), "--duration", f"{duration:g}", "--json", str(out)]
    cmd += ["--record", str(out.with_suffix(".mcap")), "--overwrite"]
    for item in extra or []:
        cmd += ["--set", item]
    t0 = time.monotonic()
    # This platoon's run, as the processes engine's column is (own_code), wherever it is started.
    done = subprocess.run(cmd, capture_output=True, text=True, env=own_code())
    total = time.monotonic() - t0
    if done.returncode != 0 or not out.exists():
        return math.nan, math.nan
    return float(json.loads(out.read_text()).get("running_s") or math.nan), total


def latency_figures(rec: Recording) -> tuple[np.ndarray, np.ndarray]:
    """Control latencies and tick round trips [ms] of a recording (empty without timing)."""
    timing = {m["tick"]: m for m in rec.topic("timing/world")}
    names = rec.robots("mpc")
    lat = []
    for n in names:
        for d in rec.topic(f"mpc/{n}/diagnostics"):
            tm = timing.get(d.get("tick"))
            if tm and n in tm["arrivals"] and isinstance(d.get("step_start"), (int, float)):
                lat.append(tm["arrivals"][n] - d["step_start"])
    trips = [max(tm["arrivals"].values()) - tm["sent"] for tm in timing.values() if tm["arrivals"]]
    return np.array(lat) * 1e3, np.array(trips) * 1e3


def _label(proc_args: list[str]) -> str:
    kind = proc_args[3] if len(proc_args) > 3 else "?"
    if kind == "controller" and "--robot" in proc_args:
        robots = proc_args[proc_args.index("--robot") + 1]
        return f"controller {robots}"
    return kind


class _Sampler:
    """Samples CPU time and peak memory of the run's processes until stopped."""

    def __init__(self) -> None:
        self.procs: dict[int, str] = {}
        self.stats: dict[str, tuple[float, float]] = {}
        self._stop = threading.Event()
        self._tick = os.sysconf("SC_CLK_TCK")
        self._thread = threading.Thread(target=self._run, daemon=True)

    def watch(self, procs: dict[str, Child]) -> None:
        for p in procs.values():
            argv = [str(a) for a in p.args] if isinstance(p.args, list | tuple) else [str(p.args)]
            self.procs.setdefault(p.pid, _label(argv))

    def _sample(self) -> None:
        for pid, label in list(self.procs.items()):
            try:
                with open(f"/proc/{pid}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
                cpu = (int(fields[11]) + int(fields[12])) / self._tick
                with open(f"/proc/{pid}/status") as f:
                    hwm = next((line.split()[1] for line in f if line.startswith("VmHWM")), None)
            except (OSError, IndexError, ValueError):
                continue  # gone: its last sample stands
            if hwm is not None:
                self.stats[label] = (cpu, int(hwm) / 1024)

    def _run(self) -> None:
        while not self._stop.is_set():
            self._sample()
            self._stop.wait(0.05)

    def __enter__(self) -> _Sampler:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()


_PROBE = """
import json, signal, sys, time
stalls = []
def stop(*_):
    raise SystemExit
signal.signal(signal.SIGTERM, stop)
try:
    while True:
        t0 = time.monotonic()
        time.sleep(0.002)
        over = time.monotonic() - t0 - 0.002
        if over > 0.005:
            stalls.append((t0, over))
finally:
    sys.stdout.write(json.dumps(stalls))
"""


class StallProbe:
    """A process that sleeps 2 ms at a time and records each oversleep over 5 ms.

    ``stalls`` (after the ``with`` block): (monotonic start, oversleep [s]) pairs.  It asks for
    SCHED_FIFO so that no process of the run can delay it (``realtime`` says if it got it).
    """

    def __init__(self) -> None:
        self.stalls: list[tuple[float, float]] = []
        self.realtime = False
        self._proc: subprocess.Popen | None = None

    @property
    def pid(self) -> int | None:
        """The probe process's PID while it runs."""
        return self._proc.pid if self._proc is not None else None

    def __enter__(self) -> StallProbe:
        self._proc = subprocess.Popen([sys.executable, "-c", _PROBE], stdout=subprocess.PIPE, text=True)
        try:
            os.sched_setscheduler(self._proc.pid, os.SCHED_FIFO, os.sched_param(10))
            self.realtime = True
        except (OSError, AttributeError):  # not permitted here: a normal-priority probe
            pass
        return self

    def __exit__(self, *exc) -> None:
        proc = self._proc
        if proc is None:
            return
        try:
            proc.send_signal(signal.SIGTERM)
            out, _ = proc.communicate(timeout=5)
            self.stalls = [(float(a), float(b)) for a, b in json.loads(out or "[]")]
        except (subprocess.TimeoutExpired, ValueError):
            proc.kill()
            proc.wait()


def missed_in_stalls(
    rec: Recording, stalls: list[tuple[float, float]], robots: int, window: float
) -> tuple[int, int]:
    """Ticks with a missed command, and those whose first ``window`` [s] overlaps a stall."""
    missed = [tm["sent"] for tm in rec.topic("timing/world") if len(tm["arrivals"]) < robots]
    hit = sum(
        1
        for sent in missed
        if any(start < sent + window and start + over + 0.002 > sent for start, over in stalls)
    )
    return len(missed), hit


def measure_run(
    followers: int,
    clock: str,
    duration: float,
    controllers_per_process: int,
    out: Path,
    seed: int = 0,
    extra: list[str] | None = None,
    progress: Callable[[float], None] | None = None,
) -> RunFigures:
    """Launch one run and measure it; ``out`` is the MCAP path (its logs go beside it)."""
    over = [
        f"platoon.followers={followers}",
        f"sim.duration={duration}",
        f'run.clock="{clock}"',
        f"run.controllers_per_process={controllers_per_process}",
        f"sim.seed={seed}",
        *(extra or []),
    ]
    cfg = load_config(None, over)
    fig = RunFigures(followers, clock, controllers_per_process, duration)
    first: list[float] = []
    t0 = time.monotonic()
    cpu0 = os.times()

    def on_tick(t: float) -> None:
        if not first:
            first.append(time.monotonic())
        if progress is not None:
            progress(t)

    probe = StallProbe()
    with _Sampler() as sampler, probe if clock == "realtime" else contextlib.nullcontext():
        res = launch(cfg, None, over, record=out, on_tick=on_tick, on_spawn=sampler.watch)
    end = time.monotonic()
    cpu1 = os.times()
    fig.ok = res.ok
    fig.total_s = end - t0
    fig.ticks = res.ticks
    if first:
        fig.first_tick_s = first[0] - t0
        fig.running_s = res.running_s  # first tick to the world's done
        fig.speed = duration / fig.running_s
    fig.nodes = dict(sorted(sampler.stats.items()))
    fig.nodes["launcher + router"] = (cpu1.user + cpu1.system - cpu0.user - cpu0.system, math.nan)
    try:
        rec = read_recording(res.recording)
    except RecordingError:
        return fig  # the run failed before its recorder wrote anything: ok is False, no figures
    done = rec.topic("world/done")
    fig.deadline_misses = int(done[-1].get("deadline_misses", 0)) if done else 0
    if clock == "realtime":
        fig.probe_realtime = probe.realtime
        fig.probe_stalls = sum(1 for _, over in probe.stalls if over > 0.010)
        fig.probe_max_stall_ms = max((over * 1e3 for _, over in probe.stalls), default=0.0)
        fig.missed_ticks, fig.missed_ticks_in_stalls = missed_in_stalls(
            rec, probe.stalls, followers + 1, cfg.run.deadline * cfg.mpc.Ts
        )
    fig.messages_per_tick = messages_per_tick(rec)
    lat, trips = latency_figures(rec)
    if len(lat):
        fig.latency_ms_median, fig.latency_ms_p99 = float(np.median(lat)), float(np.percentile(lat, 99))
    if len(trips):
        fig.round_trip_ms_median = float(np.median(trips))
        fig.round_trip_ms_p99 = float(np.percentile(trips, 99))
    metrics = summary(rec)["followers"]
    if metrics:
        fig.min_gap_m = min(m["min_gap_m"] for m in metrics.values())
        fig.collisions = sum(m["collisions"] for m in metrics.values())
    return fig
