"""Static obstacles on the floor: circles and boxes, their geometry, and reading them from a config.

Pure geometry on numbers.  A circle is its centre ``x, y`` [m] and ``radius`` [m]; a box its
centre ``x, y`` [m], its sides ``w, h`` [m] along its own axes and its heading ``theta`` [rad].
The world makes each a static pymunk body; every controller knows them from the config (a
static map, as a lab's floor plan would be); the analysis measures every robot's clearance to
them in ground truth.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from platoon.errors import ConfigError

__all__ = ["Obstacle", "obstacles_from", "clearance", "nearest_point"]

_CIRCLE = ("x", "y", "radius")
_BOX = ("x", "y", "w", "h", "theta")


@dataclass(frozen=True)
class Obstacle:
    """A circle (``radius`` > 0, ``w = h = 0``) or a box (``w, h`` > 0, ``radius = 0``) [m, rad]."""

    x: float
    y: float
    radius: float = 0.0
    w: float = 0.0
    h: float = 0.0
    theta: float = 0.0

    @property
    def is_circle(self) -> bool:
        """Whether it is a circle (else a box)."""
        return self.radius > 0

    def as_dict(self) -> dict[str, float]:
        """Its config table: ``{x, y, radius}`` or ``{x, y, w, h, theta}``."""
        keys = _CIRCLE if self.is_circle else _BOX
        return {k: getattr(self, k) for k in keys}

    def describe(self) -> str:
        """``circle at (0.5, 0.6), radius 0.05 m`` or ``box at (...), 0.2 x 0.1 m``."""
        if self.is_circle:
            return f"circle at ({self.x:g}, {self.y:g}), radius {self.radius:g} m"
        return f"box at ({self.x:g}, {self.y:g}), {self.w:g} x {self.h:g} m"

    def corners(self) -> list[tuple[float, float]]:
        """A box's corners, counter-clockwise [m] (a circle has none)."""
        c, s = math.cos(self.theta), math.sin(self.theta)
        a, b = self.w / 2, self.h / 2
        return [
            (self.x + c * u - s * v, self.y + s * u + c * v) for u, v in [(-a, -b), (a, -b), (a, b), (-a, b)]
        ]


def nearest_point(ob: Obstacle, px: float, py: float) -> tuple[float, float]:
    """The point of ``ob``'s boundary nearest to ``(px, py)`` [m] (the point itself, if inside a box)."""
    if ob.is_circle:
        dx, dy = px - ob.x, py - ob.y
        d = math.hypot(dx, dy)
        if d < 1e-12:
            return ob.x + ob.radius, ob.y
        return ob.x + ob.radius * dx / d, ob.y + ob.radius * dy / d
    c, s = math.cos(ob.theta), math.sin(ob.theta)
    u, v = c * (px - ob.x) + s * (py - ob.y), -s * (px - ob.x) + c * (py - ob.y)
    cu, cv = min(max(u, -ob.w / 2), ob.w / 2), min(max(v, -ob.h / 2), ob.h / 2)
    return ob.x + c * cu - s * cv, ob.y + s * cu + c * cv


def clearance(ob: Obstacle, px: Any, py: Any) -> Any:
    """Distance [m] from ``(px, py)`` (numbers or arrays) to ``ob``: positive outside, negative inside."""
    if ob.is_circle:
        return np.hypot(px - ob.x, py - ob.y) - ob.radius
    c, s = math.cos(ob.theta), math.sin(ob.theta)
    u, v = c * (px - ob.x) + s * (py - ob.y), -s * (px - ob.x) + c * (py - ob.y)
    du, dv = np.abs(u) - ob.w / 2, np.abs(v) - ob.h / 2
    outside = np.hypot(np.maximum(du, 0.0), np.maximum(dv, 0.0))
    return np.where((du <= 0) & (dv <= 0), np.maximum(du, dv), outside)


def obstacles_from(value: Any, key: str, source: str) -> tuple[Obstacle, ...]:
    """``[[world.obstacles]]`` tables (a list of mappings) as obstacles; one-line :class:`ConfigError`."""
    if isinstance(value, Mapping) or not isinstance(value, Sequence) or isinstance(value, str):
        raise ConfigError(f"{source}: {key}: expected a list of [[world.obstacles]] tables, got {value!r}")
    return tuple(_one(item, f"{key}[{i}]", source) for i, item in enumerate(value))


def _one(item: Any, key: str, source: str) -> Obstacle:
    if not isinstance(item, Mapping):
        raise ConfigError(f"{source}: {key}: expected a table (x, y, radius or x, y, w, h, theta): {item!r}")
    keys = _CIRCLE if "radius" in item else _BOX
    unknown = sorted(set(item) - set(keys))
    if unknown:
        raise ConfigError(
            f"{source}: {key}: unknown key {unknown[0]!r}; a circle has x, y, radius, a box x, y, w, h, theta"
        )
    vals = {}
    for k in keys:
        v = item.get(k, 0.0 if k == "theta" else None)
        if v is None:
            raise ConfigError(f"{source}: {key}: missing {k}")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ConfigError(f"{source}: {key}.{k}: expected a number, got {v!r}")
        if k in ("radius", "w", "h") and v <= 0:
            raise ConfigError(f"{source}: {key}.{k}: expected a positive number of metres, got {v!r}")
        vals[k] = float(v)
    return Obstacle(**vals)
