"""What every node of a run does on the wire: follow the ticks, take the camera's frames, get the config.

The run's own nodes (``agents``) and the node SDK (:mod:`platoon.runtime.sdk`) share these, so a
node written with the SDK keeps the same rules as platoon's own: a tick is taken only in sequence,
a controller waits for exactly the ``camera/poses`` messages ``camera/ready`` counts, and the
run's config is asked for until the launcher answers.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from platoon.control.observation import FrameBuffer
from platoon.io.messages import poses_by_robot
from platoon.io.transport import Bus, Sample, Subscription

__all__ = ["AGREE_TIMEOUT", "FrameFeed", "config_answer", "in_sequence", "served_config"]


#: Seconds a node waits for the run's config before it declares itself.
AGREE_TIMEOUT = 5.0


def served_config(bus: Bus, key: str) -> bytes | None:
    """The run's config as the launcher serves it, asked again until :data:`AGREE_TIMEOUT`.

    A node may connect in the moment between the router's opening and its queryable's
    declaration: a get then finds no queryable and ends at once, empty.  Asking once would let
    a node with another config in unchecked.
    """
    deadline = time.monotonic() + AGREE_TIMEOUT
    while True:
        left = deadline - time.monotonic()
        served = bus.fetch(key, timeout=max(0.1, min(1.0, left)))
        if served is not None or left <= 0:
            return served
        time.sleep(0.05)


def config_answer(served: bytes | None) -> dict[str, Any] | None:
    """The launcher's ``{"config": {...}, "hash": ...}``, or None if none or not of that shape."""
    if served is None:
        return None
    try:
        msg = json.loads(served)
    except ValueError:
        return None
    return msg if isinstance(msg, dict) and isinstance(msg.get("config"), dict) else None


def in_sequence(msg: dict[str, Any] | None, expected: int | None, Ts: float) -> bool:
    """Whether a clock-like message is the next tick: number ``expected`` at ``expected * Ts``.

    Ticks come one by one from the world; anything else on those keys (a replay, a stranger, a
    stale message) is dropped rather than allowed to move a node's clock.  A node that joins a
    run under way (``expected`` None: restarted) takes the first well-formed tick.  A final tick
    ahead of the expected one is taken too: the run ended there.
    """
    if msg is None:
        return False
    tick = msg["tick"] if expected is None else expected
    if msg.get("final") is True and msg["tick"] > tick:
        # The run ended at a later tick than this node has seen: a stop that came while the
        # world waited, or a node whose input stopped coming.  The end is never stale.
        tick = msg["tick"]
    return msg["tick"] == tick and abs(msg["t"] - round(tick * Ts, 9)) < 1e-9


def _count(value: Any) -> int:
    return value if isinstance(value, int) and not isinstance(value, bool) else 0


class FrameFeed:
    """One subscription to ``camera/poses``: each frame to the buffers of the robot it shows.

    Parameters
    ----------
    sub : Subscription
        The subscription to ``camera/poses``.
    buffers : mapping of str to sequence of FrameBuffer
        Per robot, the buffers its frames go to (one per follower that uses them).
    on_unreadable : callable
        Called for a message that cannot be read (whose frames they were is unknown).
    """

    def __init__(
        self,
        sub: Subscription,
        buffers: Mapping[str, Sequence[FrameBuffer]],
        on_unreadable: Callable[[], None] = lambda: None,
    ) -> None:
        self.sub = sub
        self.buffers = buffers
        self.on_unreadable = on_unreadable
        #: ``camera/poses`` messages taken (good or not), to match ``camera/ready``'s count
        self.received = 0

    def sync(self, msg: dict[str, Any]) -> None:
        """Joining a run under way: messages sent before ``msg`` went by unseen."""
        self.received = _count(msg.get("batches", 0))

    def take_until(self, msg: dict[str, Any]) -> None:
        """Every ``camera/poses`` message the camera says it sent (``msg``: a ``camera/ready``) is in."""
        want = _count(msg.get("batches", 0))
        while True:
            while (s := self.sub.try_recv()) is not None:
                self._take(s)
            if self.received >= want:
                return
            self._take(self.sub.recv())

    def _take(self, sample: Sample) -> None:
        self.received += 1
        frames = poses_by_robot(sample[1])
        if frames is None:
            self.on_unreadable()
            return
        for robot, buffers in self.buffers.items():
            for frame in frames.get(robot, ()):
                # Malformed, NaN or outside the field: counted, and the last good estimate stays.
                for buf in buffers:
                    buf.offer(frame)
