"""Old path of :mod:`platoon.tools.plots`, kept so that existing imports go on working."""

import sys

from platoon.tools import plots as _moved

sys.modules[__name__] = _moved
