"""The radio (issue 27): who hears whom, when a plan sent over a link arrives, which plans a robot holds.

Pure and seeded: the radio node (``agents.radio``) and the replay use the same code.  A link
from a sender to a receiver has a latency [s], a loss probability, bursts
of lost messages (as the camera's: the probability that a burst of ``burst_len`` starts at a
message) and a range [m] beyond which nothing arrives.  In lockstep a message made at tick k
arrives at the first tick at or after ``k + latency / Ts`` and never at tick k itself, so every
follower still decides in parallel and none waits for another's decision of the same tick.

Each link draws from its own generator, seeded by the run's seed and the two robots, so
adding a listener never changes what another link delivers.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "TOPOLOGIES",
    "Link",
    "LinkState",
    "Radio",
    "PlanBook",
    "arrival_tick",
    "align_plan",
    "listening",
    "parse_plan",
    "senders",
]

#: ``platoon.topology``: "camera" (no radio, the paper's), "predecessor" (each follower hears
#: its predecessor), "predecessor_leader" (and the leader)
TOPOLOGIES = ("camera", "predecessor", "predecessor_leader")


def listening(
    topology: str, names: Sequence[str], given: Mapping[str, Sequence[str]]
) -> dict[str, tuple[str, ...]]:
    """Whom each follower hears: its ``given`` list, else the topology's; only those who hear someone.

    ``names`` is the chain in order, leader first; a follower never hears itself.
    """
    out: dict[str, tuple[str, ...]] = {}
    for i, me in enumerate(names[1:], start=1):
        hears: tuple[str, ...] = tuple(given.get(me, ()))
        if not hears and topology != "camera":
            hears = (names[i - 1],)
            if topology == "predecessor_leader" and i > 1:
                hears += (names[0],)
        hears = tuple(r for r in dict.fromkeys(hears) if r != me)
        if hears:
            out[me] = hears
    return out


def senders(hears: Mapping[str, Sequence[str]], names: Sequence[str]) -> list[str]:
    """The robots someone hears, in the chain's order: the ones that send their plans."""
    heard = {s for v in hears.values() for s in v}
    return [n for n in names if n in heard]


@dataclass(frozen=True)
class Link:
    """One link's model: latency [s], loss probability, burst probability and length, range [m]."""

    latency: float = 0.0
    loss: float = 0.0
    burst: float = 0.0
    burst_len: int = 10
    range: float = math.inf

    def __post_init__(self) -> None:
        checks = [
            (
                self.latency >= 0 and math.isfinite(self.latency),
                f"latency must be >= 0 s, got {self.latency!r}",
            ),
            (0 <= self.loss < 1, f"loss must be in [0, 1), got {self.loss!r}"),
            (0 <= self.burst < 1, f"burst must be in [0, 1), got {self.burst!r}"),
            (self.burst_len >= 1, f"burst_len must be >= 1, got {self.burst_len!r}"),
            (self.range > 0, f"range must be > 0 m, got {self.range!r}"),
        ]
        for ok, what in checks:
            if not ok:
                raise ValueError(what)


def arrival_tick(made: int, latency: float, Ts: float) -> int:
    """The tick at which a message made at tick ``made`` arrives over a link of ``latency`` [s].

    The first tick at or after ``made + latency / Ts`` (to within 1e-9 of a period), and at
    least ``made + 1``.
    """
    return max(made + 1, math.ceil(made + latency / Ts - 1e-9))


class LinkState:
    """The draws of one link, message by message (a burst in progress is remembered).

    Parameters
    ----------
    link : Link
    seed : int
        The run's seed.
    sender, receiver : int
        The two robots' indices in the chain (leader 0, f1 1, ...).
    """

    def __init__(self, link: Link, seed: int, sender: int, receiver: int) -> None:
        self.link = link
        self.rng = np.random.default_rng([seed, sender, receiver, 0x2AD10])
        self.lost_left = 0  # messages still to lose in the burst under way

    def send(self, made: int, distance: float, Ts: float) -> int | None:
        """The tick a message made at tick ``made`` arrives, the robots ``distance`` [m] apart, or None.

        Every message draws the same numbers whatever happens to it, so the link's future does
        not depend on the robots' distances.
        """
        link = self.link
        u_burst, u_loss = self.rng.random(2)
        if self.lost_left > 0:
            self.lost_left -= 1
            return None
        if u_burst < link.burst:
            self.lost_left = link.burst_len - 1
            return None
        if u_loss < link.loss or distance > link.range:
            return None
        return arrival_tick(made, link.latency, Ts)


def align_plan(plan: Any, made: float, now: float, Ts: float, N: int) -> np.ndarray:
    """A plan's positions (N, 2) for ``now + Ts .. now + N Ts`` [s]; held at its last beyond its end.

    ``plan`` (M, 2) holds the sender's positions [m] for ``made + Ts .. made + M Ts``, ``made``
    the sim time it was made at [s] (at least one period before ``now``: :func:`arrival_tick`).
    """
    pts = np.asarray(plan, dtype=float).reshape(-1, 2)
    if not len(pts):
        raise ValueError("a plan needs at least one position")
    shift = int(round((now - made) / Ts))
    if shift < 1:
        raise ValueError(f"a plan made at {made} s is used at {now} s, not a period later")
    idx = np.minimum(shift + np.arange(N), len(pts) - 1)  # pts[j] is for made + (j + 1) Ts
    return pts[idx]


def parse_plan(msg: Any) -> bool:
    """Whether ``msg`` is a plan one can use: a robot, a tick, a time, and finite (x, y[, theta]) rows."""
    if not isinstance(msg, Mapping) or not isinstance(msg.get("robot"), str):
        return False
    tick, t, plan = msg.get("tick"), msg.get("t"), msg.get("plan")
    if not isinstance(tick, int) or isinstance(tick, bool) or not isinstance(t, (int, float)):
        return False
    if not isinstance(plan, list) or not plan:
        return False
    for row in plan:
        if not isinstance(row, list) or len(row) not in (2, 3):
            return False
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in row):
            return False
    return math.isfinite(t)


class Radio:
    """The plans in the air: sent at one tick, each link's draws decide when (or whether) they arrive.

    Parameters
    ----------
    links : mapping (sender, receiver) -> Link
    names : sequence of str
        The chain, leader first (a robot's index seeds its links).
    seed : int
    Ts : float
        The control period [s].
    """

    def __init__(
        self, links: Mapping[tuple[str, str], Link], names: Sequence[str], seed: int, Ts: float
    ) -> None:
        index = {n: i for i, n in enumerate(names)}
        # Sorted by (sender, receiver) in the chain's order: the order draws are made in.
        pairs = sorted(links, key=lambda p: (index[p[0]], index[p[1]]))
        self.links = {p: LinkState(links[p], seed, index[p[0]], index[p[1]]) for p in pairs}
        #: sender -> its links, (receiver, state), in the order draws are made in
        self.outgoing: dict[str, list[tuple[str, LinkState]]] = {}
        for (s, r), state in self.links.items():
            self.outgoing.setdefault(s, []).append((r, state))
        self.Ts = Ts
        self.in_air: list[tuple[int, int, str, dict[str, Any]]] = []  # (arrival tick, order, to, plan)
        self.order = 0
        self.sent = 0
        self.lost = 0

    def send(self, plan: Mapping[str, Any], where: Mapping[str, Sequence[float]] | None = None) -> None:
        """Send ``plan`` (``robot``, ``tick``, ``t``, ``plan``) to everyone who hears its robot.

        ``where`` gives the robots' positions [m] for the links' range (None: all in range).
        """
        s = plan["robot"]
        for r, state in self.outgoing.get(s, ()):
            dist = 0.0
            if where is not None and s in where and r in where:
                dist = math.hypot(where[s][0] - where[r][0], where[s][1] - where[r][1])
            at = state.send(int(plan["tick"]), dist, self.Ts)
            self.sent += 1
            if at is None:
                self.lost += 1
                continue
            heapq.heappush(self.in_air, (at, self.order, r, dict(plan)))
            self.order += 1

    def deliver(self, tick: int) -> dict[str, list[dict[str, Any]]]:
        """The plans that arrive by ``tick``, per receiver, in the order they were sent."""
        out: dict[str, list[dict[str, Any]]] = {}
        while self.in_air and self.in_air[0][0] <= tick:
            _, _, r, plan = heapq.heappop(self.in_air)
            out.setdefault(r, []).append(plan)
        return out


class PlanBook:
    """The newest plan a receiver holds of each sender (a late, older plan does not replace it)."""

    def __init__(self) -> None:
        self.newest: dict[str, dict[str, Any]] = {}

    def take(self, plans: Sequence[Mapping[str, Any]]) -> None:
        """Keep each of ``plans`` that is newer than what is held of its sender."""
        for p in plans:
            held = self.newest.get(p["robot"])
            if held is None or p["tick"] > held["tick"]:
                self.newest[p["robot"]] = dict(p)

    def held(self) -> dict[str, dict[str, Any]]:
        """A copy of what is held, by sender."""
        return dict(self.newest)
