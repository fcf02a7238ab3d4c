"""Old path of :mod:`platoon.io.messages`, kept so that existing imports go on working."""

import sys

from platoon.io import messages as _moved

sys.modules[__name__] = _moved
