"""Faults as part of a scenario (issue 36): ``[[faults]]`` tables and ``platoon run --fault``.

Pure.  A fault names a node of the run (``world``, ``camera``, ``leader``, ``recorder``,
``viewer``, ``radio``, ``controller-f2``), the sim time ``at`` [s] it strikes and its ``kind``:

* ``kill`` (SIGKILL), ``exit1``, ``exit0`` (the node exits with that code): the run's
  ``run.on_failure`` then decides, as for any node that dies;
* ``hang``: the node's process is stopped (SIGSTOP) for ``arg`` wall seconds, then resumed (in
  lockstep sim time does not pass meanwhile; under realtime the world's watchdog brakes its
  robot, and it commands again once resumed);
* ``drop``: each message the node puts is dropped with probability ``arg`` from ``at`` until
  ``until`` [s] (every one after ``at`` without it);
* ``delay``: each message the node puts from ``at`` until ``until`` is held ``arg`` wall seconds.

A node that waits for a dropped message (in lockstep everyone waits for the world's, the camera's,
the radio's and each command) waits until ``run.stall_timeout`` ends the run: under the realtime
clock nothing waits.  Where controllers share a process (``run.controllers_per_process``), a
kill, exit or hang of one takes its whole group; the run says so as it starts.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from platoon.errors import ConfigError

__all__ = ["Fault", "FAULT_KINDS", "SIGNALLED", "faults_from", "faults_override", "parse_fault"]

#: Every kind of fault; those :data:`SIGNALLED` are the launcher's to send to the node's process.
FAULT_KINDS = ("kill", "exit1", "exit0", "hang", "drop", "delay")
SIGNALLED = ("kill", "exit1", "exit0", "hang")
_KEYS = ("node", "at", "kind", "arg", "until")


@dataclass(frozen=True)
class Fault:
    """One fault: ``kind`` on ``node`` at sim time ``at`` [s] (see the module docstring).

    ``arg``: wall seconds of a hang or a delay, a drop's probability; ``until`` [s]: the end of a
    drop or a delay (None: the run's end).
    """

    node: str
    kind: str
    at: float
    arg: float | None = None
    until: float | None = None

    def as_dict(self) -> dict[str, Any]:
        """The fault as its ``[[faults]]`` table has it."""
        out: dict[str, Any] = {"node": self.node, "kind": self.kind, "at": self.at}
        if self.arg is not None:
            out["arg"] = self.arg
        if self.until is not None:
            out["until"] = self.until
        return out

    def active(self, t: float) -> bool:
        """Whether a drop or delay applies to a message of sim time ``t`` [s]."""
        return self.at - 1e-9 <= t and (self.until is None or t < self.until - 1e-9)

    def describe(self) -> str:
        """One phrase: ``hang of controller-f2 at 8 s for 3 s``."""
        what = ""
        if self.kind == "hang":
            what = f" for {self.arg:g} s"
        elif self.kind == "delay":
            what = f", each message held {self.arg:g} s"
        elif self.kind == "drop":
            what = f", each message dropped with p = {self.arg:g}"
        end = f" until {self.until:g} s" if self.until is not None else ""
        return f"{self.kind} of {self.node} at {self.at:g} s{what}{end}"


def faults_from(value: Any, source: str) -> tuple[Fault, ...]:
    """``[[faults]]`` tables as faults, sorted by time; a one-line :class:`ConfigError` for a bad one."""
    if isinstance(value, Mapping) or not isinstance(value, Sequence) or isinstance(value, str):
        raise ConfigError(f"{source}: faults: expected a list of [[faults]] tables, got {value!r}")
    out = [_one(item, f"{source}: faults[{i}]") for i, item in enumerate(value)]
    return tuple(sorted(out, key=lambda f: f.at))


def _one(item: Any, where: str) -> Fault:
    if not isinstance(item, Mapping):
        raise ConfigError(f"{where}: expected a table with node, at and kind, got {item!r}")
    unknown = sorted(set(item) - set(_KEYS))
    if unknown:
        raise ConfigError(f"{where}: unknown key {unknown[0]!r}; a fault has {', '.join(_KEYS)}")
    node, kind = item.get("node"), item.get("kind")
    if not isinstance(node, str) or not node:
        raise ConfigError(
            f'{where}.node: expected a node\'s name (e.g. "radio", "controller-f2"), got {node!r}'
        )
    if kind not in FAULT_KINDS:
        raise ConfigError(f"{where}.kind: expected one of {', '.join(FAULT_KINDS)}, got {kind!r}")
    nums = {}
    for k in ("at", "arg", "until"):
        v = item.get(k)
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v)):
            raise ConfigError(f"{where}.{k}: expected a number, got {v!r}")
        nums[k] = None if v is None else float(v)
    at, arg, until = nums["at"], nums["arg"], nums["until"]
    if at is None or at < 0:
        raise ConfigError(f"{where}.at: expected a sim time >= 0 s, got {item.get('at')!r}")
    if kind in ("hang", "delay") and (arg is None or arg <= 0):
        raise ConfigError(f"{where}.arg: a {kind} needs arg, its wall seconds (> 0)")
    if kind == "drop" and (arg is None or not 0 < arg <= 1):
        raise ConfigError(
            f"{where}.arg: a drop needs arg, the probability a message is dropped (0 < arg <= 1)"
        )
    if kind in ("kill", "exit1", "exit0") and arg is not None:
        raise ConfigError(f"{where}.arg: a {kind} takes none")
    if until is not None and (kind not in ("drop", "delay") or until <= at):
        raise ConfigError(f"{where}.until: only a drop or a delay ends, and after at ({at:g} s)")
    return Fault(node, str(kind), at, arg, until)


def parse_fault(text: str) -> Fault:
    """``NODE:KIND@T[:ARG]`` (``--fault radio:kill@8``, ``--fault controller-f2:hang@5:3``)."""
    head, at_sep, tail = text.partition("@")
    node, kind_sep, kind = head.rpartition(":")
    if not at_sep or not kind_sep or not node:
        raise ConfigError(
            f"--fault {text}: expected NODE:KIND@T[:ARG], e.g. radio:kill@8 or controller-f2:hang@5:3"
        )
    at_text, _, arg_text = tail.partition(":")
    try:
        at = float(at_text)
        arg = float(arg_text) if arg_text else None
    except ValueError:
        raise ConfigError(
            f"--fault {text}: T and ARG are numbers (seconds, or a drop's probability)"
        ) from None
    table: dict[str, Any] = {"node": node, "kind": kind, "at": at}
    if arg is not None:
        table["arg"] = arg
    return _one(table, f"--fault {text}")


def faults_override(faults: Sequence[Fault]) -> str:
    """The ``--set`` line that gives a run exactly ``faults`` (what ``--fault`` adds, for the nodes)."""
    tables = []
    for f in faults:
        cells = [f'{k}="{v}"' if isinstance(v, str) else f"{k}={float(v)!r}" for k, v in f.as_dict().items()]
        tables.append("{" + ",".join(cells) + "}")
    return "faults=[" + ",".join(tables) + "]"
