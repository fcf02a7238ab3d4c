"""platoon: two-wheeled robots in a platoon, each follower steered by an exact hybrid MPC.

The package is laid out in wings; the pure ones import nothing of Zenoh, MCAP, pymunk, typer or
matplotlib:

- :mod:`platoon.control` (pure): robot models, the tracking problem, :class:`HybridMPC`, the
  follower controller, leader profiles;
- :mod:`platoon.solvers` (pure but for the solver libraries): the backends of the MPC;
- :mod:`platoon.sim`: layout and camera model (pure), the pymunk world, the one-process loop;
- :mod:`platoon.io`: keys and schemas, the bus (an interface, an in-memory bus, Zenoh), MCAP;
- :mod:`platoon.tools`: launcher, replay, analysis, figures, benchmarks and the CLI.

:mod:`platoon.config` and :mod:`platoon.errors` serve every wing.  The modules directly in this
folder besides those two (``platoon.mpc``, ``platoon.launcher``, ...) are the paths the code had
before the wings; they re-export the moved modules so that existing imports keep working.
"""

from platoon.config import load_config
from platoon.control.controller import FollowerController
from platoon.control.mpc import HybridMPC, Solution
from platoon.problem.params import MPCParams

__all__ = ["FollowerController", "HybridMPC", "MPCParams", "Solution", "load_config"]
