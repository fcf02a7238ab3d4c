"""Maneuvers (issue 27): robots that leave the platoon and join it, as scripted ``[[events]]``.

Pure.  A run's robots are ``platoon.followers`` followers and the leader; those a ``join`` event
names are not in the chain at the start: they stand parked at their start pose (an obstacle to
the others) until they join.  :class:`Schedule` says, for every tick, the chain in force (who
follows whom, leader first), each robot's role and the extra gap a robot opens for a joiner.

* ``leave``: from ``at`` the robot is out of the chain and drives to ``(x, y)`` and parks; the
  robot behind it follows its predecessor from that tick on.
* ``join`` at the tail (no ``after``): from ``at`` the robot follows the last of the chain.
* ``join`` after P: from ``at`` the robot behind P opens a gap, its desired distance growing by
  d_des + the robot's length (ramped over ``open`` seconds); at ``at + open`` the chain re-forms
  P -> joiner -> the robot that was behind P.

The schedule is a function of the config alone, so every node computes the same one; the world
publishes it on the ``topology`` key (one message at the start and one per change) and the
followers take their predecessor from those messages, waiting at a change for the one of its tick.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from platoon.errors import ConfigError

__all__ = ["Event", "Schedule", "events_from", "joiners"]

KINDS = ("leave", "join")


@dataclass(frozen=True)
class Event:
    """One maneuver: ``kind`` ("leave" or "join"), the ``robot``, the sim time ``at`` [s].

    A leave's parking point ``x, y`` [m]; a join's ``after`` (the robot it joins behind, ""
    for the tail) and ``open`` [s], how long the robot behind takes to open the gap.
    """

    kind: str
    robot: str
    at: float
    after: str = ""
    x: float = 0.0
    y: float = 0.0
    open: float = 4.0

    def as_dict(self) -> dict[str, Any]:
        """The event as its ``[[events]]`` table has it (only what applies to its kind)."""
        out: dict[str, Any] = {"kind": self.kind, "robot": self.robot, "at": self.at}
        if self.kind == "leave":
            out.update(x=self.x, y=self.y)
        elif self.after:
            out.update(after=self.after, open=self.open)
        return out


_KEYS = {"leave": ("kind", "robot", "at", "x", "y"), "join": ("kind", "robot", "at", "after", "open")}


def events_from(value: Any, source: str) -> tuple[Event, ...]:
    """``[[events]]`` tables as events, sorted by time; a one-line :class:`ConfigError` for a bad one."""
    if isinstance(value, Mapping) or not isinstance(value, Sequence) or isinstance(value, str):
        raise ConfigError(f"{source}: events: expected a list of [[events]] tables, got {value!r}")
    out = []
    for i, item in enumerate(value):
        where = f"{source}: events[{i}]"
        if not isinstance(item, Mapping) or item.get("kind") not in KINDS:
            raise ConfigError(f'{where}: expected a table with kind = "leave" or "join", got {item!r}')
        unknown = sorted(set(item) - set(_KEYS[item["kind"]]))
        if unknown:
            raise ConfigError(
                f"{where}: unknown key {unknown[0]!r}; a {item['kind']} has {', '.join(_KEYS[item['kind']])}"
            )
        if not isinstance(item.get("robot"), str):
            raise ConfigError(f"{where}: robot: expected a follower's name, got {item.get('robot')!r}")
        nums = {k: item[k] for k in ("at", "x", "y", "open") if k in item}
        for k, v in nums.items():
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ConfigError(f"{where}.{k}: expected a number, got {v!r}")
        if "at" not in nums or nums["at"] < 0:
            raise ConfigError(f"{where}.at: expected a time >= 0 s, got {item.get('at')!r}")
        if item["kind"] == "leave" and not {"x", "y"} <= set(nums):
            raise ConfigError(f"{where}: a leave needs x and y, where the robot parks [m]")
        if nums.get("open", 1.0) <= 0:
            raise ConfigError(f"{where}.open: expected a positive number of seconds, got {nums['open']!r}")
        after = item.get("after", "")
        if not isinstance(after, str):
            raise ConfigError(f"{where}.after: expected a robot's name, got {after!r}")
        out.append(Event(item["kind"], item["robot"], **{k: float(v) for k, v in nums.items()}, after=after))
    return tuple(sorted(out, key=lambda e: e.at))


def _where(e: Event, i: int) -> str:
    return f"events[{i}] ({e.kind} {e.robot} at {e.at:g} s)"


def _check_step(e: Event, i: int, chain: list[str], names: Sequence[str]) -> None:
    """Event ``i`` can happen to ``chain``, the chain in force when it takes effect (else ConfigError)."""
    where = _where(e, i)
    if e.robot not in names[1:]:
        raise ConfigError(f"{where}: {e.robot!r} is not a follower of this run ({', '.join(names[1:])})")
    when = f"then ({', '.join(chain)})"
    if e.kind == "leave" and e.robot not in chain:
        raise ConfigError(f"{where}: {e.robot} is not in the chain {when}")
    if e.kind == "join" and e.robot in chain:
        raise ConfigError(f"{where}: {e.robot} is in the chain already {when}")
    if e.kind == "join" and e.after and e.after not in chain:
        raise ConfigError(
            f"{where}: after: {e.after!r} is not in the chain at {e.at + e.open:g} s, when the join "
            f"takes effect ({', '.join(chain)})"
        )


def _behind(chain: Sequence[str], robot: str) -> str | None:
    """The robot behind ``robot`` in ``chain`` (None: it is the last, or not in it)."""
    if robot not in chain:
        return None
    at = chain.index(robot) + 1
    return chain[at] if at < len(chain) else None


def joiners(events: Sequence[Event]) -> list[str]:
    """The robots whose first event is a join: parked, out of the chain, until then."""
    first: dict[str, str] = {}
    for e in events:
        first.setdefault(e.robot, e.kind)
    return [r for r, kind in first.items() if kind == "join"]


@dataclass(frozen=True)
class Opening:
    """A robot opening a gap for a joiner: from tick ``start`` to ``end`` (the re-forming)."""

    robot: str
    start: int
    end: int


class Schedule:
    """The chain in force and every robot's role, tick by tick, from the config's events.

    Parameters
    ----------
    names : sequence of str
        Every robot of the run, leader first.
    events : sequence of Event
    Ts : float
        The control period [s].
    """

    def __init__(self, names: Sequence[str], events: Sequence[Event], Ts: float) -> None:
        self.Ts = Ts
        chain = [n for n in names if n not in joiners(events)]
        #: (first tick, chain) of every chain in force, the first at tick 0
        self.chains: list[tuple[int, tuple[str, ...]]] = [(0, tuple(chain))]
        #: robot -> every leave of it, (tick, parking point), in time order
        self.leaves: dict[str, list[tuple[int, tuple[float, float]]]] = {}
        self.openings: list[Opening] = []
        steps = []  # (tick, order, what to do)
        for i, e in enumerate(events):
            if e.kind == "leave":
                self.leaves.setdefault(e.robot, []).append((self._tick(e.at), (e.x, e.y)))
            steps.append((self._tick(e.at + (e.open if e.kind == "join" and e.after else 0.0)), i, e))
        for tick, i, e in sorted(steps, key=lambda s: (s[0], s[1])):
            chain = list(self.chains[-1][1])
            _check_step(e, i, chain, names)
            if e.kind == "leave":
                chain.remove(e.robot)
            elif not e.after:
                chain.append(e.robot)
            else:
                follower, start = _behind(chain, e.after), self._tick(e.at)
                opener = _behind(self.chain(start), e.after) if start < tick else follower
                if follower != opener:
                    raise ConfigError(
                        f"{_where(e, i)}: the chain behind {e.after} changes while the gap opens "
                        f"({opener or 'none'} behind it at {e.at:g} s, {follower or 'none'} at "
                        f"{e.at + e.open:g} s)"
                    )
                if follower is not None:
                    self.openings.append(Opening(follower, start, tick))
                chain.insert(chain.index(e.after) + 1, e.robot)
            if self.chains[-1][0] == tick:
                self.chains[-1] = (tick, tuple(chain))
            else:
                self.chains.append((tick, tuple(chain)))
        if any(len(c) < 2 for _, c in self.chains):
            raise ConfigError("events: the chain must keep a follower")

    def _tick(self, t: float) -> int:
        return math.ceil(t / self.Ts - 1e-9)

    def changes(self) -> list[int]:
        """The ticks at which a new chain comes into force (0 first)."""
        return [t for t, _ in self.chains]

    def chain(self, tick: int) -> tuple[str, ...]:
        """The chain in force at ``tick``, leader first."""
        return next(c for t, c in reversed(self.chains) if t <= tick)

    def predecessor(self, robot: str, tick: int) -> str | None:
        """Whom ``robot`` follows at ``tick`` (None: it is not in the chain then)."""
        chain = self.chain(tick)
        i = chain.index(robot) if robot in chain else 0
        return chain[i - 1] if i > 0 else None

    def role(self, robot: str, tick: int) -> str:
        """``"chain"``, ``"leaving"`` (out, to its parking point) or ``"parked"`` (a joiner, until then)."""
        if robot in self.chain(tick):
            return "chain"
        return "leaving" if self._leave(robot, tick) is not None else "parked"

    def _leave(self, robot: str, tick: int) -> tuple[float, float] | None:
        """Where ``robot`` parks after its last leave at or before ``tick`` (None: none yet)."""
        park = None
        for at, point in self.leaves.get(robot, ()):
            if at <= tick:
                park = point
        return park

    def situation(
        self, robot: str, tick: int, chain: Sequence[str] | None = None
    ) -> tuple[str, dict[str, Any]]:
        """Whom ``robot`` follows at ``tick`` and what its controller is told (an observation's ``extra``).

        ``chain`` is the chain in force (the ``topology`` key's; default the schedule's).  In the
        chain: its predecessor, and ``opening`` (0..1) while it opens a gap for a joiner.  Out of
        it: itself, and ``role`` "leaving" with the ``park`` point (of its last leave), or
        "parked".  ``place``: its place in the chain (1 behind the leader), for a follower that
        hears the leader.
        """
        chain = tuple(chain) if chain is not None else self.chain(tick)
        if robot in chain and chain.index(robot) > 0:
            s, place = self.opening(robot, tick), chain.index(robot)
            return chain[place - 1], ({"opening": s, "place": place} if s > 0 else {"place": place})
        park = self._leave(robot, tick)
        if park is not None:
            return robot, {"role": "leaving", "park": list(park)}
        return robot, {"role": "parked"}

    def opening(self, robot: str, tick: int) -> float:
        """How far open ``robot``'s gap for a joiner is at ``tick``: 0 (none) to 1 (fully open)."""
        for o in self.openings:
            if o.robot == robot and o.start <= tick < o.end:
                ramp = max(1, round(0.75 * (o.end - o.start)))
                return min(1.0, (tick - o.start + 1) / ramp)
        return 0.0
