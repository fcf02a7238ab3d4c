"""What every node gets: its config, run id, keys and a bus; and the checks every node makes."""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from platoon.config import Config
from platoon.control.chain import node_names, robot_names
from platoon.io.messages import Keys

if TYPE_CHECKING:
    from platoon.io.bus import ZenohBus

log = logging.getLogger("agents")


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

    @property
    def keys(self) -> Keys:
        """Key builders of the run."""
        return Keys(self.run)

    @property
    def names(self) -> list[str]:
        """Every robot of the run, leader first."""
        return robot_names(self.cfg.platoon.followers)

    def bus(self, name: str) -> ZenohBus:
        """A Zenoh session for the node called ``name`` (its liveliness name); a context manager."""
        from platoon.io.auth import read_credential
        from platoon.io.bus import ZenohBus

        cred = read_credential(self.auth, name) if self.auth else None
        tls = None
        if self.endpoint.startswith("tls/"):
            from platoon.errors import UsageError
            from platoon.io.tls import client_tls

            if not self.tls_dir:
                raise UsageError("--connect tls/...: give --tls-dir (ca.pem, cert.pem, key.pem)")
            tls = client_tls(self.tls_dir)
        return ZenohBus(self.endpoint, name, self.keys, auth=cred, tls=tls)


def nice(increment: int) -> None:
    """Lower this process's priority by ``increment``, where the OS allows it."""
    try:
        os.nice(increment)
    except OSError as exc:
        log.debug("nice(%d) refused: %s", increment, exc)


def expected_nodes(followers: int) -> list[str]:
    """Liveliness names of the nodes the world waits for before the first tick."""
    return node_names(followers)


def in_sequence(msg: dict[str, Any] | None, expected: int | None, Ts: float) -> bool:
    """Whether a clock-like message is the next tick: number ``expected`` at ``expected * Ts``.

    Ticks come one by one from the world; anything else on those keys (a replay, a stranger, a
    stale message) is dropped rather than allowed to move a node's clock.  A node that joins a
    run under way (``expected`` None: restarted) takes the first well-formed tick.
    """
    if msg is None:
        return False
    tick = msg["tick"] if expected is None else expected
    return msg["tick"] == tick and abs(msg["t"] - round(tick * Ts, 9)) < 1e-9
