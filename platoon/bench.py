"""Old path of :mod:`platoon.tools.bench`, kept so that existing imports go on working."""

import sys

from platoon.tools import bench as _moved

sys.modules[__name__] = _moved
