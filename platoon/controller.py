"""Old path of :mod:`platoon.control.controller` (``smooth_frames`` now in ``observation``)."""

from platoon.control.controller import (
    FollowerController,
    Step,
    from_config,
    predict_leader,
    to_moving_frame,
)
from platoon.control.observation import smooth_frames

__all__ = ["FollowerController", "Step", "from_config", "predict_leader", "smooth_frames", "to_moving_frame"]
