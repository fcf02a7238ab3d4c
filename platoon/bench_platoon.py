"""Old path of :mod:`platoon.tools.bench_platoon`, kept so that existing imports go on working."""

import sys

from platoon.tools import bench_platoon as _moved

sys.modules[__name__] = _moved
