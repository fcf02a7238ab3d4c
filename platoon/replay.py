"""Old path of :mod:`platoon.tools.replay`, kept so that existing imports go on working."""

import sys

from platoon.tools import replay as _moved

sys.modules[__name__] = _moved
