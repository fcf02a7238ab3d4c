"""Old path of :mod:`platoon.control.leader`, kept so that existing imports go on working."""

import sys

from platoon.control import leader as _moved

sys.modules[__name__] = _moved
