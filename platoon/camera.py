"""Old path of :mod:`platoon.sim.camera` (``in_field`` now in :mod:`platoon.control.observation`)."""

from platoon.control.observation import in_field
from platoon.sim.camera import CameraModel, interpolate

__all__ = ["CameraModel", "in_field", "interpolate"]
