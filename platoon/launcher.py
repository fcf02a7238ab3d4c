"""Old path of :mod:`platoon.tools.launcher`, kept so that existing imports go on working."""

import sys

from platoon.tools import launcher as _moved

sys.modules[__name__] = _moved
