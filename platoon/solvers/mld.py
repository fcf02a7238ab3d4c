"""The MLD form of one MPC step over the horizon (Eqs. 1, 2, 7): data for the MIQP backends.

Pure numpy: the matrices of each prediction step, with the candidate modes reachable from the
measured one and big-M values sized by the reachable headings.
"""

from __future__ import annotations

from platoon.problem.model import MLDStep, max_heading_step, mld_step
from platoon.problem.params import MPCParams
from platoon.problem.tracking import TrackingData

__all__ = ["build_mld_horizon"]


def build_mld_horizon(params: MPCParams, data: TrackingData) -> list[MLDStep]:
    """The MLD matrices of each prediction step for this measurement (candidates, big-M)."""
    m = params.max_mode_jump
    dmax = max_heading_step(params.Ts, params.r, params.l, params.omega_min, params.omega_max)
    th0 = float(data.q0[2])
    steps = []
    for k in range(params.horizon):
        cands = tuple(range(data.j0 - k * m, data.j0 + k * m + 1))
        steps.append(
            mld_step(
                cands,
                (th0 - k * dmax, th0 + k * dmax),
                params.modes,
                params.Ts,
                params.r,
                params.l,
                params.omega_min,
                params.omega_max,
                margin=params.cell_margin if k >= 1 else 0.0,
            )
        )
    return steps
