"""The tracking problem of one MPC step: reference, safety points and the cost as least squares.

Pure functions of (parameters, state, leader prediction); docs/design.md, "Reference and safety point".
The decision variable everywhere is the stacked wheel-speed sequence
``w = (omega_L(0), omega_R(0), ..., omega_L(N-1), omega_R(N-1))`` [rad/s]; ``u(k)`` follows as
``omega(k) - omega(k-1)``.  The cost of Eq. 8, constants included, is ``|M w - c|^2`` where only
the position rows of M depend on the mode sequence.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from platoon.control.model import mode_of

__all__ = ["TrackingData", "tracking_data"]


@dataclass(frozen=True)
class TrackingData:
    """Everything about one step that does not depend on the mode sequence.

    Attributes
    ----------
    q0 : array (5,)
        (x, y, theta, omega_L(t-1), omega_R(t-1)).
    j0 : int
        Extended mode holding theta(t).
    ref : array (N, 3)
        q_e(k+1|t) = (p_e(k), theta_e(k)).
    e : array (N, 2)
        Unit vectors from the follower to the predicted leader.
    pc : array (N, 2)
        Safety points p_c(k).
    lead : array (N, 2)
        Predicted leader positions.
    safety_rhs : array (N,)
        ``e_k . (p_c(k) - p(t))``: Eq. 13 reads ``e_k . (p(k+1) - p(t)) <= safety_rhs[k]``.
    c : array (5N,)
        Right-hand side of the least-squares cost (weights applied).
    """

    q0: np.ndarray
    j0: int
    ref: np.ndarray
    e: np.ndarray
    pc: np.ndarray
    lead: np.ndarray
    safety_rhs: np.ndarray
    c: np.ndarray


def tracking_data(params, state: np.ndarray, leader: np.ndarray) -> TrackingData:
    """Build the sequence-independent data of one step.

    Parameters
    ----------
    params : MPCParams
    state : array (5,)
        (x [m], y [m], theta [rad], omega_L(t-1), omega_R(t-1) [rad/s]) in any frame.
    leader : array (N, 2)
        Predicted leader positions [m] for t+1..t+N in the same frame.
    """
    q0 = np.asarray(state, dtype=float).reshape(5)
    lead = np.asarray(leader, dtype=float)
    N = params.horizon
    if lead.shape != (N, 2):
        raise ValueError(f"leader must have shape ({N}, 2), got {lead.shape}")
    if not (math.isfinite(q0.sum()) and math.isfinite(lead.sum())):
        raise ValueError("state and leader must be finite")
    # Per-step scalar arithmetic: N is small, and numpy's per-call overhead would dominate.
    x0, y0, th0, wl, wr = q0.tolist()
    back_e, back_c = params.desired_distance((wl, wr)), params.safe_distance
    sqx, sqy, sqt = (math.sqrt(v) for v in params.Q)
    srl, srr = (math.sqrt(v) for v in params.R)
    rows, c = [], [0.0] * (5 * N)
    for k, (lx, ly) in enumerate(lead.tolist()):
        dx, dy = lx - x0, ly - y0
        dist = math.hypot(dx, dy)
        ex, ey = (dx / dist, dy / dist) if dist >= 1e-9 else (math.cos(th0), math.sin(th0))
        the = math.atan2(ey, ex)
        # Unwrap to within pi of the *current* heading (docs/design.md, "Reference and safety point").
        the = th0 + (the - th0 + math.pi) % (2 * math.pi) - math.pi
        pex, pey = lx - back_e * ex, ly - back_e * ey
        pcx, pcy = lx - back_c * ex, ly - back_c * ey
        rows.append((pex, pey, the, ex, ey, pcx, pcy, ex * (pcx - x0) + ey * (pcy - y0)))
        c[5 * k : 5 * k + 3] = (sqx * (pex - x0), sqy * (pey - y0), sqt * (the - th0))
    c[3], c[4] = srl * wl, srr * wr  # u(0) = omega(0) - omega(t-1)
    table = np.array(rows)  # one array, sliced into views
    return TrackingData(
        q0=q0,
        j0=mode_of(th0, params.modes),
        ref=table[:, 0:3],
        e=table[:, 3:5],
        pc=table[:, 5:7],
        lead=lead,
        safety_rhs=table[:, 7],
        c=np.array(c),
    )
