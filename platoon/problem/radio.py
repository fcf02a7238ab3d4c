"""The radio's link model (issue 27): when a plan sent over one link arrives, or that it is lost.

Pure and seeded.  A link from a sender to a receiver has a latency [s], a loss probability, bursts
of lost messages (as the camera's: the probability that a burst of ``burst_len`` starts at a
message) and a range [m] beyond which nothing arrives.  In lockstep a message made at tick k
arrives at the first tick at or after ``k + latency / Ts`` and never at tick k itself, so every
follower still decides in parallel and none waits for another's decision of the same tick.

Each link draws from its own generator, seeded by the run's seed and the two robots, so
adding a listener never changes what another link delivers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["Link", "LinkState", "arrival_tick", "align_plan"]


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


def align_plan(plan: np.ndarray, made: float, now: float, Ts: float, N: int) -> np.ndarray:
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
