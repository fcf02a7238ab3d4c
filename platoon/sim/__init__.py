"""The simulated lab: layout, camera model, pymunk world and the single-process loop.

Importing this package loads nothing heavy: ``platoon.sim.world`` (pymunk) is imported only by
whoever needs the world.  ``from platoon.sim import simulate`` still works (the old module path
``platoon.sim``): those names are looked up on first use.
"""

from __future__ import annotations

from typing import Any

__all__ = ["SimResult", "robot_names", "simulate"]


def __getattr__(name: str) -> Any:
    if name in __all__:
        from platoon.sim import loop

        return getattr(loop, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
