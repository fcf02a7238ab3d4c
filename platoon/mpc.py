"""Old path of :mod:`platoon.control.mpc`, kept so that existing imports go on working."""

import sys

from platoon.control import mpc as _moved

sys.modules[__name__] = _moved
