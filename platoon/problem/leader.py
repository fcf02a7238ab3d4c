"""Scripted leader paths: wheel speeds as a pure function of sim time.

A :class:`Profile` is a list of segments, each holding for ``duration`` seconds and ramping the
forward speed linearly from the previous segment's end value to ``v`` while turning at yaw rate
``w``; it is drawn from wherever the leader starts.  :class:`Commands` drives through waypoints
(:func:`track_waypoints`).  Both are *leader paths*: ``wheels(t, r, l)``, ``duration`` [s] and
``events``, the instants a report measures from (``decel_start``: the leader starts to slow down).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from platoon.errors import ConfigError
from platoon.problem.model import exact_step

__all__ = [
    "Segment",
    "Profile",
    "Commands",
    "PROFILES",
    "LEADER_GROUP",
    "profile",
    "registered_leaders",
    "track_waypoints",
]

#: The entry-point group in which an installed package registers its leader paths.
LEADER_GROUP = "platoon.leaders"


def registered_leaders() -> list[str]:
    """Names of the leader paths installed packages register (entry points ``platoon.leaders``)."""
    from importlib import metadata  # deferred: asked only for a profile that is no shipped one

    return sorted(ep.name for ep in metadata.entry_points(group=LEADER_GROUP))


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
    """A named leader profile; ``decel_start`` [s] marks where the leader starts to slow down.

    ``marks`` are further events, (t [s], name), e.g. where a lane change starts.
    """

    name: str
    segments: tuple[Segment, ...]
    decel_start: float | None = None
    marks: tuple[tuple[float, str], ...] = ()

    @property
    def events(self) -> tuple[tuple[float, str], ...]:
        """Every event, (t [s], name), in time order (``decel_start`` among them)."""
        dec = ((self.decel_start, "decel_start"),) if self.decel_start is not None else ()
        return tuple(sorted(self.marks + dec))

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


def _figure_eight(v: float = 0.08, radius: float = 0.35) -> Profile:
    """Two lobes of ``radius`` [m], left then right, at ``v`` [m/s]: one lap, then a stop.

    From its start the leader turns left round a circle whose centre is ``radius`` to its
    left, then right round one to its right: back where it started, heading as it started.
    """
    lobe = 2 * math.pi * radius / v
    w = v / radius
    return Profile(
        "figure_eight",
        (Segment(1.0, v), Segment(lobe, v, w), Segment(lobe, v, -w), Segment(1.0, 0.0)),
        decel_start=1.0 + 2 * lobe,
        marks=((1.0, "lap_start"), (1.0 + lobe, "lobe_change")),
    )


def _lane_change(v: float = 0.09, w: float = 0.3, turn: float = 2.67) -> Profile:
    """Straight, then an S of two arcs (left, right: about 0.18 m to the side), straight, stop."""
    return Profile(
        "lane_change",
        (
            Segment(1.0, v),
            Segment(3.0, v),
            Segment(turn, v, w),
            Segment(turn, v, -w),
            Segment(3.0, v),
            Segment(2.0, 0.0),
        ),
        decel_start=7.0 + 2 * turn,
        marks=((4.0, "lane_change_start"), (4.0 + 2 * turn, "lane_change_end")),
    )


PROFILES["figure_eight"] = _figure_eight()
PROFILES["lane_change"] = _lane_change()


@dataclass(frozen=True)
class Commands:
    """A leader path given as one wheel command per control period (e.g. :func:`track_waypoints`).

    ``wheels(t, r, l)`` returns the command of the period holding ``t`` (the r and l it was made
    for, not the ones passed); after the last, a standstill.
    """

    name: str
    Ts: float
    commands: tuple[tuple[float, float], ...]
    events: tuple[tuple[float, str], ...] = ()

    @property
    def duration(self) -> float:
        """Scripted time [s]; after it the leader stands still."""
        return len(self.commands) * self.Ts

    @property
    def decel_start(self) -> float | None:
        """When the leader starts to slow down [s], if an event says so."""
        return next((t for t, name in self.events if name == "decel_start"), None)

    def wheels(self, t: float, r: float, l: float) -> tuple[float, float]:
        """Wheel speeds (omega_L, omega_R) [rad/s] at time ``t`` [s]."""
        k = int(math.floor(t / self.Ts + 1e-9))
        return self.commands[k] if 0 <= k < len(self.commands) else (0.0, 0.0)


def _on_path(ts: np.ndarray, xy: np.ndarray, t: float) -> np.ndarray:
    """The waypoints' position [m] at ``t`` [s], linear in between, held before and after."""
    return np.array([np.interp(t, ts, xy[:, 0]), np.interp(t, ts, xy[:, 1])])


def track_waypoints(
    waypoints: np.ndarray,
    start: tuple[float, float, float],
    Ts: float,
    r: float,
    l: float,
    omega_max: float,
    *,
    lookahead: float = 0.5,
    settle: float = 3.0,
    name: str = "waypoints",
) -> Commands:
    """The wheel commands that drive a robot from ``start`` through ``waypoints`` (rows t, x, y).

    The reference is the waypoints joined by straight lines, passed at their times.  Each
    period the robot (simulated here with Eq. 4 and the nominal r, l) aims at the reference
    point ``lookahead`` seconds ahead: forward speed rho / lookahead (rho its distance) times
    cos(alpha) when it faces it (alpha the bearing, never backwards), turning at
    2 sin(alpha) / lookahead; both wheels scaled down together (the same arc) to within
    ``omega_max``.  After the last waypoint it goes on for up to ``settle`` seconds to reach
    it, then stands.  Events: ``path_end`` at the last waypoint's time.
    """
    wp = np.asarray(waypoints, dtype=float)
    ts, xy = wp[:, 0], wp[:, 1:3]
    pose = np.array(start, dtype=float)
    cmds: list[tuple[float, float]] = []
    for k in range(int(math.ceil((ts[-1] + settle) / Ts))):
        t = k * Ts
        dx, dy = _on_path(ts, xy, t + lookahead) - pose[:2]
        rho = math.hypot(dx, dy)
        if t >= ts[-1] and rho < 2e-3:
            break
        alpha = (math.atan2(dy, dx) - pose[2] + math.pi) % (2 * math.pi) - math.pi
        v = rho / lookahead * max(math.cos(alpha), 0.0)
        w = 2.0 * math.sin(alpha) / lookahead
        wl, wr = (v - 0.5 * w * l) / r, (v + 0.5 * w * l) / r
        scale = min(1.0, omega_max / max(abs(wl), abs(wr), 1e-12))
        cmd = (wl * scale, wr * scale)
        cmds.append(cmd)
        pose = exact_step(pose, np.array(cmd), Ts, r, l)
    return Commands(name, Ts, tuple(cmds), ((float(ts[-1]), "path_end"),))


def profile(name: str) -> Profile:
    """The leader profile called ``name``; :class:`ConfigError` listing the known ones otherwise."""
    try:
        return PROFILES[name]
    except KeyError:
        raise ConfigError(f"unknown leader profile {name!r}; known: {', '.join(sorted(PROFILES))}") from None
