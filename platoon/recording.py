"""Old path of :mod:`platoon.io.recording`, kept so that existing imports go on working."""

import sys

from platoon.io import recording as _moved

sys.modules[__name__] = _moved
