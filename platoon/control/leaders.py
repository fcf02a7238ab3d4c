"""The leader's path a run names (``leader.profile``): shipped, waypoints, or a user's own.

``leader.profile`` is

* a shipped profile (:data:`platoon.problem.leader.PROFILES`: ``paper``, ``curve``,
  ``stop_and_go``, ``emergency_stop``, ``figure_eight``, ``lane_change``);
* ``"waypoints"``: drive through ``leader.waypoints`` (rows [t, x, y]: [s], [m], [m], world
  frame) or the rows of the CSV file ``leader.path`` (a header naming the columns ``t``, ``x``,
  ``y``; other columns ignored; a relative path is taken from the working folder), times strictly
  increasing (:func:`platoon.problem.leader.track_waypoints` says how it drives);
* a name registered in the entry-point group ``platoon.leaders``, or
  ``"package.module:function"``: ``function(cfg)`` returns a leader path, any object with
  ``wheels(t, r, l) -> (omega_L, omega_R)``, ``duration`` [s] and ``events`` ((t, name) pairs).

The recording names the path that ran and holds its events (:func:`leader_record`), so a report
never needs to build it again.
"""

from __future__ import annotations

import csv
import importlib
import json
import math
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from platoon.config import Config
from platoon.errors import ConfigError
from platoon.problem.leader import LEADER_GROUP, PROFILES, track_waypoints
from platoon.problem.model import exact_step
from platoon.problem.obstacles import clearance

__all__ = ["leader_path", "read_waypoints", "leader_record", "check_path_clear"]


def read_waypoints(path: str | Path) -> np.ndarray:
    """Rows (t, x, y) of a CSV file with a header naming t, x, y; :class:`ConfigError` else."""
    where = f"leader.path {str(path)!r}"
    try:
        with open(path, newline="") as f:
            reader = csv.reader(f)
            header = [h.strip() for h in next(reader, [])]
            rows = [dict(zip(header, (v.strip() for v in row))) for row in reader if row]
    except FileNotFoundError:
        raise ConfigError(f"{where}: no such file") from None
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise ConfigError(f"{where}: cannot read: {exc}") from None
    missing = [c for c in ("t", "x", "y") if c not in header]
    if missing:
        raise ConfigError(f"{where}: no column {', '.join(missing)} (the header must name t, x, y)")
    try:
        data = [[float(row[c]) for c in ("t", "x", "y")] for row in rows]
    except (TypeError, ValueError):
        raise ConfigError(f"{where}: every t, x, y must be a number") from None
    return _checked(np.array(data, dtype=float).reshape(-1, 3), where)


def _checked(wp: np.ndarray, where: str) -> np.ndarray:
    if len(wp) < 2:
        raise ConfigError(f"{where}: needs at least 2 waypoints, got {len(wp)}")
    if not np.isfinite(wp).all():
        raise ConfigError(f"{where}: every t, x, y must be finite")
    back = np.flatnonzero(np.diff(wp[:, 0]) <= 0)
    if len(back):
        i = int(back[0]) + 1
        raise ConfigError(
            f"{where}: time goes backwards at row {i + 1} (t = {wp[i, 0]:g} after {wp[i - 1, 0]:g})"
        )
    if wp[0, 0] < 0:
        raise ConfigError(f"{where}: the first waypoint's t is negative ({wp[0, 0]:g})")
    return wp


def _user(kind: str) -> Any:
    eps = {ep.name: ep for ep in metadata.entry_points(group=LEADER_GROUP)}
    target = eps[kind].value if kind in eps else kind
    module, sep, name = target.partition(":")
    if not sep or not module or not name:
        raise ConfigError(f"leader.profile: unknown profile {kind!r}; known: {', '.join(sorted(PROFILES))}")
    try:
        obj: Any = importlib.import_module(module)
    except Exception as exc:
        raise ConfigError(f"leader.profile {kind!r}: cannot import {module}: {exc}") from None
    for part in name.split("."):
        obj = getattr(obj, part, None)
        if obj is None:
            raise ConfigError(f"leader.profile {kind!r}: {module} has no {name}")
    if not callable(obj):
        raise ConfigError(f"leader.profile {kind!r}: {name} is not a function")
    return obj


def leader_path(cfg: Config) -> Any:
    """The leader path of the run (see the module docstring); :class:`ConfigError` if none."""
    kind, lead = cfg.leader.profile, cfg.leader
    if kind in PROFILES:
        return PROFILES[kind]
    if kind == "waypoints":
        if lead.path and lead.waypoints:
            raise ConfigError("leader: give waypoints or path, not both")
        if lead.path:
            wp = read_waypoints(lead.path)
        elif lead.waypoints:
            wp = _checked(np.array(lead.waypoints, dtype=float), "leader.waypoints")
        else:
            raise ConfigError('leader.profile = "waypoints": give leader.waypoints or leader.path')
        mine = cfg.for_robot("leader").robot  # its own wheels and limit
        start = cfg.start_overrides().get("leader", (lead.x, lead.y, lead.theta))
        return track_waypoints(wp, start, cfg.mpc.Ts, mine.r, mine.l, mine.omega_max)
    path = _user(kind)(cfg)
    missing = [a for a in ("wheels", "duration", "events") if not hasattr(path, a)]
    if missing:
        raise ConfigError(f"leader.profile {kind!r}: its path has no {', '.join(missing)}")
    return path


def check_path_clear(cfg: Config, path: Any) -> None:
    """:class:`ConfigError` naming the obstacle and the time if the leader's ``path`` runs into one.

    The leader is driven as the world drives it (its own wheels, every physics substep, from
    its start pose) over the run's duration; its body (``world.robot_radius``) must keep off
    every obstacle.
    """
    if not cfg.world.obstacles:
        return
    mine = cfg.for_robot("leader")
    r = mine.robot.r * (1.0 + mine.world.radius_error) * (1.0 - mine.world.slip)
    q = np.array(cfg.layout()[0][0], dtype=float)
    Ts, sub = cfg.mpc.Ts, cfg.world.substeps
    for n in range(int(round(cfg.sim.duration / Ts))):
        limit = mine.robot.omega_max
        wheels = np.clip(path.wheels(n * Ts, mine.robot.r, mine.robot.l), -limit, limit)
        for s in range(sub):
            q = exact_step(q, wheels, Ts / sub, r, mine.robot.l)
            for j, ob in enumerate(cfg.world.obstacles):
                if clearance(ob, float(q[0]), float(q[1])) < mine.world.robot_radius:
                    t = n * Ts + (s + 1) * Ts / sub
                    raise ConfigError(
                        f"leader.profile {cfg.leader.profile!r}: the leader's path runs into "
                        f"obstacle{j} ({ob.describe()}) at t = {t:.2f} s"
                    )


def leader_record(cfg: Config) -> dict[str, str]:
    """The recording's ``leader`` metadata: the profile that ran, its duration and events."""
    path = leader_path(cfg)
    events = [{"t": float(t), "name": str(name)} for t, name in path.events]
    duration = float(path.duration)
    return {
        "profile": cfg.leader.profile,
        "duration_s": json.dumps(duration if math.isfinite(duration) else None),
        "events": json.dumps(events),
    }
