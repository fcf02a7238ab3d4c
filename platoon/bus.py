"""Old path of :mod:`platoon.io.bus`, kept so that existing imports go on working."""

import sys

from platoon.io import bus as _moved

sys.modules[__name__] = _moved
