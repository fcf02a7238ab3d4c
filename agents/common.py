"""What every node gets: its config, run id, keys and a bus session."""

from __future__ import annotations

import gc
import time
from dataclasses import dataclass

from platoon.bus import Node
from platoon.config import Config
from platoon.messages import Keys, robot_names


@dataclass
class NodeContext:
    """Inputs of a node process."""

    cfg: Config
    run: str
    endpoint: str
    robot: str | None = None
    #: the node joins a run under way (restarted): it syncs to the next tick it sees
    joining: bool = False

    @property
    def keys(self) -> Keys:
        return Keys(self.run)

    @property
    def names(self) -> list[str]:
        return robot_names(self.cfg.platoon.followers)

    def node(self, name: str) -> Node:
        return Node(self.endpoint, name, self.keys)


def settle() -> None:
    """Call once a node is set up: move what it has built out of the garbage collector's way.

    A full collection walks every live object (numpy, Zenoh, ProxSuite and their modules: some
    hundred thousand); frozen objects are skipped, so a collection in the loop costs
    microseconds, not the milliseconds that show up as a late command.
    """
    gc.collect()
    gc.freeze()


def expected_nodes(followers: int) -> list[str]:
    """Liveliness names of the nodes the world waits for before the first tick."""
    return ["recorder", "camera", "leader"] + [f"controller-f{k}" for k in range(1, followers + 1)]


def in_sequence(msg: dict | None, expected: int | None, Ts: float) -> bool:
    """Whether a clock-like message is the next tick: number ``expected`` at ``expected * Ts``.

    Ticks come one by one from the world; anything else on those keys (a replay, a stranger, a
    stale message) is dropped rather than allowed to move a node's clock.  A node that joins a
    run under way (``expected`` None: restarted) takes the first well-formed tick.
    """
    if msg is None:
        return False
    tick = msg["tick"] if expected is None else expected
    return msg["tick"] == tick and abs(msg["t"] - round(tick * Ts, 9)) < 1e-9


def wait_alive(node: Node, names: list[str], timeout: float) -> list[str]:
    """Wait until every named node holds its liveliness token; returns those still missing.

    A liveliness subscriber with history sees the tokens already declared and each new one as
    it comes, so this returns as soon as the last node is up.
    """
    import zenoh

    prefix = node.keys.alive("")
    sub = node.session.liveliness().declare_subscriber(
        node.keys.alive("*"), zenoh.handlers.FifoChannel(1024), history=True)
    deadline = time.monotonic() + timeout
    missing = set(names)
    try:
        while missing and time.monotonic() < deadline:
            sample = sub.try_recv()
            if sample is None:
                time.sleep(0.002)
                continue
            if sample.kind == zenoh.SampleKind.PUT:
                missing.discard(str(sample.key_expr)[len(prefix):])
    finally:
        sub.undeclare()
    return sorted(missing)
