"""What every node gets: its config, run id, keys and a bus session."""

from __future__ import annotations

import time
from dataclasses import dataclass

from platoon.bus import Node
from platoon.config import Config
from platoon.messages import Keys
from platoon.sim import robot_names


@dataclass
class NodeContext:
    """Inputs of a node process."""

    cfg: Config
    run: str
    endpoint: str
    robot: str | None = None

    @property
    def keys(self) -> Keys:
        return Keys(self.run)

    @property
    def names(self) -> list[str]:
        return robot_names(self.cfg.platoon.followers)

    def node(self, name: str) -> Node:
        return Node(self.endpoint, name, self.keys)


def expected_nodes(followers: int) -> list[str]:
    """Liveliness names of the nodes the world waits for before the first tick."""
    return ["recorder", "camera", "leader"] + [f"controller-f{k}" for k in range(1, followers + 1)]


def wait_alive(node: Node, names: list[str], timeout: float) -> list[str]:
    """Poll liveliness until every name is up; returns those still missing at the timeout."""
    deadline = time.monotonic() + timeout
    prefix = node.keys.alive("")
    missing = list(names)
    while True:
        seen = set()
        for reply in node.session.liveliness().get(node.keys.alive("*"), timeout=1.0):
            try:
                seen.add(str(reply.ok.key_expr)[len(prefix):])
            except Exception:  # noqa: BLE001 - an error reply names nobody
                pass
        missing = [n for n in names if n not in seen]
        if not missing or time.monotonic() > deadline:
            return missing
        time.sleep(0.02)


def drain(sub, handle) -> int:
    """Hand every queued sample of ``sub`` to ``handle``; returns how many."""
    n = 0
    while True:
        sample = sub.try_recv()
        if sample is None:
            return n
        handle(sample)
        n += 1
