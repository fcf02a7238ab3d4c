"""Old path of :mod:`platoon.sim.world` and :mod:`platoon.sim.layout`."""

from platoon.sim.layout import platoon_layout
from platoon.sim.world import World

__all__ = ["World", "platoon_layout"]
