"""Old path of :mod:`platoon.solvers.cplex`, kept so that existing imports go on working."""

import sys

from platoon.solvers import cplex as _moved

sys.modules[__name__] = _moved
