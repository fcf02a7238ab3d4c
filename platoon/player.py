"""Old path of :mod:`platoon.io.player`, kept so that existing imports go on working."""

import sys

from platoon.io import player as _moved

sys.modules[__name__] = _moved
