"""What a controller makes of camera frames: which it keeps, and the predecessor's position.

Frames are the ``pose`` messages of the camera (dicts with ``t`` [s] capture time, ``x``, ``y``
[m], ``theta`` [rad]).  The same policy serves the controller node and the replay, which
rebuilds what a controller held from a recording.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from platoon.control.protocol import Observation

__all__ = ["FrameBuffer", "in_field", "observe", "smooth_frames"]

Frame = dict[str, Any]


def in_field(x: float, y: float, field: tuple[float, float], margin: float = 0.5) -> bool:
    """Whether a frame's position [m] can be a robot's: inside the field, give or take ``margin``.

    A controller drops (and counts) any other frame as broken.
    """
    return -margin <= x <= field[0] + margin and -margin <= y <= field[1] + margin


class FrameBuffer:
    """The frames of one robot that a controller keeps.

    A frame is kept when it is well formed, inside the field and newer than the newest kept
    one; the newest ``size`` are held.  Malformed frames (None: oversized, not JSON, NaN, wrong
    shape) count as ``dropped``, frames outside the field as ``rejected``.

    Parameters
    ----------
    field : (float, float)
        Camera field (w, h) [m].
    size : int
        How many frames to hold.
    """

    def __init__(self, field: tuple[float, float], size: int = 16) -> None:
        self.field = field
        self.frames: deque[Frame] = deque(maxlen=size)
        self.dropped = 0
        self.rejected = 0
        #: frames kept since :meth:`take_fresh` was last called
        self.fresh = 0

    @property
    def latest(self) -> Frame | None:
        """The newest kept frame, or None before the first."""
        return self.frames[-1] if self.frames else None

    def offer(self, frame: Frame | None) -> bool:
        """Keep ``frame`` if the policy allows; returns whether it was kept."""
        if frame is None:
            self.dropped += 1
            return False
        if not in_field(frame["x"], frame["y"], self.field):
            self.rejected += 1
            return False
        if self.frames and frame["t"] <= self.frames[-1]["t"]:
            return False
        self.frames.append(frame)
        self.fresh += 1
        return True

    def take_fresh(self) -> int:
        """How many frames were kept since the last call (at most the frames held)."""
        n, self.fresh = min(self.fresh, len(self.frames)), 0
        return n

    def hold(self, frames: Iterable[Frame], fresh: int) -> FrameBuffer:
        """Hold exactly ``frames`` (oldest first), ``fresh`` of them new: what ``replay`` rebuilds."""
        self.frames = deque(frames, maxlen=self.frames.maxlen)
        self.fresh = fresh
        return self


def smooth_frames(frames: Iterable[Mapping[str, Any]], window: float) -> tuple[np.ndarray, list[float]]:
    """Mean position [m] of the frames captured within ``window`` [s] of the newest one.

    ``frames`` are dicts with ``t``, ``x``, ``y`` in capture order.  Returns the mean and the
    capture times it was taken over (the newest frame always counts).  Held as the
    predecessor's position, the mean of the frames since the last step (3 at 30 fps) halves
    the pixel and noise error of a single frame, at the price of lagging a moving
    predecessor by about half the window.
    """
    frames = list(frames)
    if not frames:
        raise ValueError("smooth_frames needs at least one frame")
    last = frames[-1]
    newest, reach = last["t"], window - 1e-6
    # One loop, sums from 0 in capture order (what sum() over the frames used adds up).
    sx = sy = 0
    times = []
    for f in frames:
        if f is last or newest - f["t"] < reach:
            sx += f["x"]
            sy += f["y"]
            times.append(f["t"])
    n = len(times)
    return np.array([sx / n, sy / n]), times


def observe(
    t: float,
    tick: int,
    robot: str,
    pred: str,
    buffers: Mapping[str, FrameBuffer],
    sent: Iterable[tuple[float, float, float]],
    **fields: Any,
) -> Observation:
    """What ``robot``'s controller is given at ``tick``.

    The frames ``buffers`` hold (and how many came since the last call) and the commands ``sent``;
    ``fields``: its other fields (:func:`platoon.control.protocol.situation`).
    """
    frames = {r: tuple(b.frames) for r, b in buffers.items()}
    fresh = {r: b.take_fresh() for r, b in buffers.items()}
    return Observation(t, tick, robot, pred, frames, fresh, tuple(sent), **fields)
