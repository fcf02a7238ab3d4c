"""Scripted leader profiles: wheel speeds as a pure function of sim time.

A profile is a list of segments, each holding for ``duration`` seconds and ramping the forward
speed linearly from the previous segment's end value to ``v`` while turning at yaw rate ``w``.
"""

from __future__ import annotations

from dataclasses import dataclass

from platoon.errors import ConfigError

__all__ = ["Segment", "Profile", "PROFILES", "profile"]


@dataclass(frozen=True)
class Segment:
    """One piece of a leader profile.

    Parameters
    ----------
    duration : float
        How long the segment lasts [s].
    v : float
        Forward speed reached at the end of the segment [m/s] (linear ramp from the start).
    w : float
        Yaw rate during the segment [rad/s].
    """

    duration: float
    v: float
    w: float = 0.0


@dataclass(frozen=True)
class Profile:
    """A named leader profile; ``decel_start`` [s] marks where the leader starts to slow down."""

    name: str
    segments: tuple[Segment, ...]
    decel_start: float | None = None

    @property
    def duration(self) -> float:
        """Total scripted time [s]; after it the leader stands still."""
        return sum(s.duration for s in self.segments)

    def speeds(self, t: float) -> tuple[float, float]:
        """Forward speed [m/s] and yaw rate [rad/s] at time ``t`` [s]."""
        start, v0 = 0.0, 0.0
        for seg in self.segments:
            if t < start + seg.duration:
                frac = (t - start) / seg.duration
                return v0 + (seg.v - v0) * frac, seg.w
            start += seg.duration
            v0 = seg.v
        return 0.0, 0.0

    def wheels(self, t: float, r: float, l: float) -> tuple[float, float]:
        """Wheel speeds (omega_L, omega_R) [rad/s] at time ``t`` for wheel radius r, track l."""
        v, w = self.speeds(t)
        return (v - 0.5 * w * l) / r, (v + 0.5 * w * l) / r


PROFILES: dict[str, Profile] = {
    # The paper's setting (Figs. 6-11): a 2-D course at a speed the followers can hold,
    # decelerating part-way and stopping; 18 s in all.
    "paper": Profile(
        "paper",
        (
            Segment(1.0, 0.09),
            Segment(3.0, 0.09),
            Segment(3.0, 0.09, 0.25),
            Segment(3.0, 0.09),
            Segment(2.0, 0.03),
            Segment(2.0, 0.03),
            Segment(1.0, 0.0),
        ),
        decel_start=10.0,
    ),
    "curve": Profile(
        "curve",
        (
            Segment(1.0, 0.08),
            Segment(4.0, 0.08, 0.35),
            Segment(4.0, 0.08, -0.35),
            Segment(4.0, 0.08, 0.2),
            Segment(2.0, 0.0),
        ),
        decel_start=13.0,
    ),
    "stop_and_go": Profile(
        "stop_and_go",
        (
            Segment(1.0, 0.09),
            Segment(2.0, 0.09),
            Segment(1.0, 0.0),
            Segment(1.5, 0.0),
            Segment(1.0, 0.09),
            Segment(2.0, 0.09, 0.15),
            Segment(1.0, 0.0),
            Segment(1.5, 0.0),
            Segment(1.0, 0.09),
            Segment(2.0, 0.09),
            Segment(1.5, 0.0),
        ),
        decel_start=3.0,
    ),
    # Full speed, then a stop without warning: the wheels go to zero within one step.
    "emergency_stop": Profile(
        "emergency_stop",
        (
            Segment(1.0, 0.09),
            Segment(5.0, 0.09, 0.1),
            Segment(1e-3, 0.0),
        ),
        decel_start=6.0,
    ),
}


def profile(name: str) -> Profile:
    """The leader profile called ``name``; :class:`ConfigError` listing the known ones otherwise."""
    try:
        return PROFILES[name]
    except KeyError:
        raise ConfigError(f"unknown leader profile {name!r}; known: {', '.join(sorted(PROFILES))}") from None
