"""The scenario's faults, injected by the launcher (``[[faults]]``, ``platoon run --fault``).

At the first clock tick at or past a fault's ``at`` the launcher sends its signal to the node's
process (``kill``: SIGKILL; ``exit1``/``exit0``: SIGUSR1/SIGUSR2, which a node of a run with
faults takes as "exit with that code"; ``hang``: SIGSTOP, then SIGCONT ``arg`` wall seconds
later) and, for every kind, records the fault as an event on ``control/fault`` (the launcher's
key: the router's session, outside the access rules).  ``drop`` and ``delay`` are the node's own
to apply (:mod:`agents.common`), from the config; their event marks when they start.
"""

from __future__ import annotations

import logging
import os
import signal
import threading
from collections.abc import Callable, Mapping
from typing import Any

from platoon.config import Config
from platoon.io.graph import Unit
from platoon.io.messages import Keys, encode
from platoon.problem.faults import SIGNALLED, Fault

__all__ = ["Injector", "SIGNALS", "group_notes"]

log = logging.getLogger(__name__)

#: The signal each signalled kind sends (a hang's SIGSTOP is followed by a SIGCONT).
SIGNALS = {"kill": signal.SIGKILL, "exit1": signal.SIGUSR1, "exit0": signal.SIGUSR2, "hang": signal.SIGSTOP}


class Injector:
    """``spawn(procs)`` and ``tick(t)`` for the launcher: each fault at its tick, once, recorded.

    Parameters
    ----------
    cfg : Config
        The run's config (its ``faults``, ``mpc.Ts``).
    put : callable
        ``put(key, payload)`` on the router's session.
    keys : Keys
    """

    def __init__(self, cfg: Config, put: Callable[[str, bytes], Any], keys: Keys) -> None:
        self.faults = list(cfg.faults)
        self.put, self.keys, self.Ts = put, keys, cfg.mpc.Ts
        self.procs: dict[str, Any] = {}
        self.done: set[int] = set()
        self.timers: list[threading.Timer] = []

    def spawn(self, procs: Mapping[str, Any]) -> None:
        """The run's processes, by node (the dict the supervisor updates on a restart)."""
        self.procs = procs  # type: ignore[assignment]

    def tick(self, t: float) -> None:
        """A clock tick at sim time ``t`` [s]: the faults due by then."""
        for i, fault in enumerate(self.faults):
            if i not in self.done and t >= fault.at - 1e-9:
                self.done.add(i)
                self._strike(fault, t)

    def _strike(self, fault: Fault, t: float) -> None:
        proc = self.procs.get(fault.node)
        sent = False
        if fault.kind in SIGNALLED and proc is not None and proc.poll() is None:
            try:
                os.kill(proc.pid, SIGNALS[fault.kind])
                sent = True
            except ProcessLookupError:
                pass
            if sent and fault.kind == "hang":
                timer = threading.Timer(float(fault.arg or 0.0), _resume, (proc.pid,))
                timer.daemon = True
                timer.start()
                self.timers.append(timer)
        elif fault.kind not in SIGNALLED:
            sent = True  # the node applies it itself, from the config
        tick = int(round(t / self.Ts))
        event = {"t": round(t, 9), "tick": tick, "kind": "fault", "fault": fault.kind, "node": fault.node,
                 "at": fault.at, "injected": sent, **({"arg": fault.arg} if fault.arg is not None else {}),
                 **({"until": fault.until} if fault.until is not None else {})}  # fmt: skip
        self.put(self.keys.fault, encode(event))
        log.info(
            "fault injected at t = %g s: %s%s", t, fault.describe(), "" if sent else " (node not running)"
        )

    def close(self) -> None:
        """Resume any node still held by a hang (the run ended first), and stop the timers."""
        for timer in self.timers:
            if timer.is_alive():
                timer.cancel()
                timer.function(*timer.args)


def _resume(pid: int) -> None:
    try:
        os.kill(pid, signal.SIGCONT)
    except ProcessLookupError:
        pass


def group_notes(cfg: Config, units: list[Unit]) -> list[str]:
    """One line per signalled fault on a controller that shares its process: the group it takes."""
    out = []
    for fault in cfg.faults:
        unit = next((u for u in units if fault.node in u.names), None)
        if fault.kind in SIGNALLED and unit is not None and len(unit.names) > 1:
            out.append(
                f"the {fault.kind} of {fault.node} at {fault.at:g} s takes its process's every controller: "
                f"{', '.join(unit.names)} (run.controllers_per_process = 1 to keep it to one)"
            )
    return out
