"""Old path of :mod:`platoon.control.model`, kept so that existing imports go on working."""

import sys

from platoon.control import model as _moved

sys.modules[__name__] = _moved
