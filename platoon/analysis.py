"""Old path of :mod:`platoon.tools.analysis`, kept so that existing imports go on working."""

import sys

from platoon.tools import analysis as _moved

sys.modules[__name__] = _moved
