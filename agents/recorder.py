"""Recorder node: every message of the run's key space into ``recordings/<run>.mcap``."""

from __future__ import annotations

import json
import logging
import platform
import time
from collections.abc import Callable
from importlib import metadata as importlib_metadata
from pathlib import Path

from agents.common import TERM_DRAIN, TERMINATED, NodeContext, Waits
from agents.writer import WriterProcess, summarize
from platoon.config import Config
from platoon.control.leaders import leader_record
from platoon.io.graph import RunGraph, run_graph
from platoon.io.machine import machine_record
from platoon.io.messages import MAX_PAYLOAD, SCHEMAS, Keys, conforms, decode, parse
from platoon.io.recording import Recorder, Recording
from platoon.io.scene import SceneBuilder
from platoon.io.transport import Bus
from platoon.runtime.paths import RunPaths
from platoon.shipped import platoon_version

log = logging.getLogger("agents.recorder")


def versions() -> dict[str, str]:
    """Versions of Python and of the packages a recording depends on."""
    out = {"python": platform.python_version(), "platoon": platoon_version()}
    for pkg in ("numpy", "proxsuite", "eclipse-zenoh", "mcap", "pymunk", "foxglove-sdk"):
        try:
            # None for a distribution without a version (seen for a checkout on PYTHONPATH).
            out[pkg] = importlib_metadata.version(pkg) or "unknown"
        except importlib_metadata.PackageNotFoundError:
            out[pkg] = "unknown"
    return out


_WALL = Waits()

#: How long the recorder sleeps when its queue is empty [s].  Draining in batches instead of
#: blocking on every message spares a thread wake-up per message (about 100 a tick at K = 10;
#: the CPU it saves: docs/benchmarks.md, "Design choices, measured").
POLL = 0.01


class Provenance:
    """What each node of the run said it is (its ``node/<node>`` message), for the ``nodes`` record.

    Keyed by robot for the controllers and the leader, by node name for the rest; a node the run
    needs that said nothing (started by someone else, e.g. an SDK node) is ``{"kind": "external"}``.
    """

    def __init__(self, graph: RunGraph, metadata: dict[str, dict[str, str]]) -> None:
        self.prefix = graph.keys.node("")
        version = metadata.get("versions", {}).get("platoon", "unknown")
        self.expected = {name: _entry_name(name) for name in graph.needed()}
        self.seen: dict[str, dict] = {"recorder": {"kind": "recorder", "version": version, "command": ""}}

    def take(self, msg: dict | None) -> None:
        """Note one ``node`` message (ignored if malformed)."""
        if msg is not None and conforms(msg, SCHEMAS["node"]):
            self.seen[_entry_name(msg["node"])] = {
                k: msg[k] for k in ("kind", "version", "command", "source") if k in msg
            }

    def record(self) -> dict[str, str]:
        """The metadata record: entry name -> its JSON."""
        out = dict(self.seen)
        for entry in self.expected.values():
            out.setdefault(entry, {"kind": "external"})
        return {k: json.dumps(v, sort_keys=True) for k, v in sorted(out.items())}


def _entry_name(node: str) -> str:
    """``controller-f1`` -> ``f1``; other nodes by their name."""
    return node[len("controller-") :] if node.startswith("controller-") else node


def order_hold(cfg: Config) -> float:
    """Sim time [s] the recorder holds a message for the rest of its instant (:class:`Recorder`'s ``hold``).

    In a lockstep run an instant's messages all come within a tick or so of the next's (the
    world waits for every command): 2.5 ticks.  A realtime run is ordered only as its
    messages come (nothing to make equal across engines; a hard kill takes less).
    """
    return 2.5 * cfg.mpc.Ts if cfg.run.clock == "lockstep" else 0.0


def run(
    cfg: Config,
    bus: Bus,
    keys: Keys,
    path: Path | None,
    metadata: dict[str, dict[str, str]],
    *,
    sleep: Callable[[float], None] = time.sleep,
    settled: Callable[[float], bool] = _WALL.settled,
    keep: Recording | None = None,
    apart: bool = False,
) -> int:
    """Record every message under the run's keys into ``path`` until the world says done.

    ``sleep`` is how the recorder waits when its queue is empty, ``settled(since)`` whether the
    run is quiet enough to end, the done having come at ``since`` (:class:`agents.common.Waits`).
    ``keep``, if given, gets every message as written (what the run holds, for its summary);
    ``path`` None writes no file; ``apart``: a process of its own writes it
    (:mod:`agents.writer`), and holds the run for its summary.
    """
    # Foxglove's channels at half the control period (18 Hz): smooth in a 3D panel, and a
    # quarter of the records the recorder would write for every physics substep.
    # A run writes about 25 KB/s per robot: 10 KB of chunk per robot is under half a second of
    # it, all a hard kill can take (the file is flushed as each chunk is finished).
    robots = cfg.platoon.followers + 1
    chunk = min(256, 10 * robots) * 1024
    graph = run_graph(cfg, keys)
    order, hold = graph.instant_order(), order_hold(cfg)
    if apart and path is not None:
        writer = WriterProcess(path, cfg.to_dict(), chunk, order=order, hold=hold)
        rec = Recorder(None, metadata, keep=keep, apart=writer)
    else:
        scene = SceneBuilder.for_config(cfg.to_dict()) if path is not None else None
        rec = Recorder(path, metadata, scene=scene, chunk_size=chunk, keep=keep, order=order, hold=hold)
    nodes = Provenance(graph, metadata)
    decoding = rec.decodes  # (a file written apart decodes there)
    received: dict[str, int] = {}  # per key, what was written: checked against what was sent
    try:
        sub = bus.subscribe(keys.all, size=1 << 20)
        bus.ready()
        done_at = None
        while True:
            sample = sub.try_recv()  # the queue holds seconds of a long chain: poll, in batches
            if TERMINATED and (sample is None or time.monotonic() - TERMINATED[0] > TERM_DRAIN):
                log.info("SIGTERM: the recording finished with what had come")
                return 0
            if sample is None:
                # After the world says done, stop once the bus has been quiet for a moment.
                if done_at is not None and settled(done_at):
                    return 0
                rec.flush()
                sleep(POLL)
                continue
            key, payload = sample
            if len(payload) > MAX_PAYLOAD:
                continue  # oversized: not recorded
            received[key] = received.get(key, 0) + 1
            msg = None
            if decoding or key.startswith(nodes.prefix):
                try:
                    msg = decode(payload)
                except ValueError:
                    pass
            rec.write(key, payload, msg)
            if key.startswith(nodes.prefix):
                nodes.take(msg)
            elif key == keys.done and parse(payload, "done") is not None:
                done_at = time.monotonic()
            elif done_at is not None:
                done_at = time.monotonic()
    finally:
        rec.add_metadata("nodes", nodes.record())
        rec.add_metadata("received", {k: str(n) for k, n in sorted(received.items())})
        rec.finish()


def main(ctx: NodeContext) -> int:
    """The recorder: :func:`run` on the node's bus, into ``ctx.record``.

    With neither a file nor a recording to keep the run in, the run's default file; with only the
    latter (the one-process engine's run without a file), no file.
    """
    path = ctx.record if ctx.record is not None or ctx.keep is not None else RunPaths.of(ctx.run).recording
    meta = {
        "config": {"toml_json": json.dumps(ctx.cfg.to_dict()), "run": ctx.run},
        "versions": versions(),
        "machine": machine_record(),
        "leader": leader_record(ctx.cfg),
    }
    # On the processes engine, asked to (``--summary``), the run is also held here as it is
    # written, for its summary: the command's table then needs no reading back of the file (a
    # restarted recorder has only a part of the run: it holds nothing).  Its bytes only: this
    # process shares the cores with the run's nodes, and a run's worth of decoded messages is a
    # run's worth of objects for its collector to walk.
    held = (
        Recording(path, as_decoded=False)
        if ctx.summarize and ctx.keep is None and path is not None and not ctx.joining
        else None
    )
    with ctx.bus("recorder") as bus:
        code = run(ctx.cfg, bus, ctx.keys, path, meta, sleep=ctx.waits.sleep, settled=ctx.waits.settled,
                   keep=ctx.keep if ctx.keep is not None else held, apart=ctx.apart)  # fmt: skip
    if held is not None and code == 0 and not TERMINATED:
        summarize(held, RunPaths(held.path).summary)
    return code
