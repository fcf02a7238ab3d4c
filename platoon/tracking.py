"""Old path of :mod:`platoon.control.tracking`, kept so that existing imports go on working."""

import sys

from platoon.control import tracking as _moved

sys.modules[__name__] = _moved
