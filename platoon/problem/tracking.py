"""The tracking problem of one MPC step: reference, safety points and the cost as least squares.

Pure functions of (parameters, state, leader prediction); docs/design.md, "Reference and safety point".
The decision variable everywhere is the stacked wheel-speed sequence
``w = (omega_L(0), omega_R(0), ..., omega_L(N-1), omega_R(N-1))`` [rad/s]; ``u(k)`` follows as
``omega(k) - omega(k-1)``.  The cost of Eq. 8, constants included, is ``|M w - c|^2`` where only
the position rows of M depend on the mode sequence.
"""

from __future__ import annotations

import functools
import math
from types import ModuleType
from typing import Any, NamedTuple

import numpy as np

from platoon.problem.model import mode_of
from platoon.problem.params import MPCParams

__all__ = ["TrackingData", "tracking_data", "plan_reference", "guards_at", "compiled"]


@functools.cache
def compiled() -> ModuleType:
    """The module :mod:`platoon.problem.compiled`, imported (numba and all) on the first call.

    Importing numba takes a noticeable part of a second, which a process that never solves (the CLI's
    other commands, the world, the camera) should not pay.
    """
    from platoon.problem import compiled as module

    return module


def _retarget(table: np.ndarray, c: np.ndarray, q0: np.ndarray, target: np.ndarray, sq: Any) -> None:
    """Put ``target`` as the reference of every step (or of each) into ``table`` and ``c``, in place.

    Headings unwrapped to within pi of the current one, as the table's own are.
    """
    N = table.shape[0]
    if target.shape not in ((3,), (N, 3)) or not np.isfinite(target).all():
        raise ValueError(f"target must be 3 finite numbers or ({N}, 3) of them, got {target!r}")
    rows = np.broadcast_to(target, (N, 3))
    for k in range(N):
        tx, ty, th = float(rows[k, 0]), float(rows[k, 1]), float(rows[k, 2])
        th = float(q0[2]) + (th - float(q0[2]) + math.pi) % (2 * math.pi) - math.pi
        table[k, 0], table[k, 1], table[k, 2] = tx, ty, th
        c[5 * k] = sq[0] * (tx - q0[0])
        c[5 * k + 1] = sq[1] * (ty - q0[1])
        c[5 * k + 2] = sq[2] * (th - q0[2])


def plan_reference(params: MPCParams, state: np.ndarray, plan: np.ndarray) -> np.ndarray:
    """The references (N, 3) that predicted leader positions ``plan`` (N, 2) give, the table's way.

    Each is d_des straight behind the plan's position of its step, heading towards it (the
    same kernel as the table's own references): with a predecessor's plan as its prediction,
    the follower aims behind where the predecessor said it would be, while Eq. 13 keeps to
    where it was seen.
    """
    q0 = np.ascontiguousarray(state, dtype=float).reshape(5)
    lead = np.ascontiguousarray(plan, dtype=float)
    if lead.shape != (params.horizon, 2):
        raise ValueError(f"plan must have shape ({params.horizon}, 2), got {lead.shape}")
    d_des, sq = params.desired_distance(q0[3:5]), params.weights_sqrt
    table, _, finite = compiled().table(q0, lead, d_des, params.safe_distance, sq)
    if not finite:
        raise ValueError("state and plan must be finite")
    return table[:, 0:3].copy()


class TrackingData(NamedTuple):
    """Everything about one step that does not depend on the mode sequence (immutable).

    A named tuple rather than a frozen dataclass: one is built every step, and at short
    horizons a frozen dataclass's constructor costs as much as the arithmetic.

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
    rows_e, rows_rhs, rows_step : arrays (R, 2), (R,), (R,) of int
        Every safety row of Eq. 13's form, ``rows_e[r] . (p(k+1) - p(t)) <= rows_rhs[r]`` with
        ``k = rows_step[r]``: the leader's N rows (``e``, ``safety_rhs``) first, then any
        others (``mpc.avoid = "all"``: other robots, obstacles).
    """

    q0: np.ndarray
    j0: int
    ref: np.ndarray
    e: np.ndarray
    pc: np.ndarray
    lead: np.ndarray
    safety_rhs: np.ndarray
    c: np.ndarray
    rows_e: np.ndarray
    rows_rhs: np.ndarray
    rows_step: np.ndarray


def tracking_data(
    params: MPCParams,
    state: np.ndarray,
    leader: np.ndarray,
    target: np.ndarray | None = None,
    guards: np.ndarray | None = None,
) -> TrackingData:
    """Build the sequence-independent data of one step.

    Parameters
    ----------
    params : MPCParams
    state : array (5,)
        (x [m], y [m], theta [rad], omega_L(t-1), omega_R(t-1) [rad/s]) in any frame.
    leader : array (N, 2)
        Predicted leader positions [m] for t+1..t+N in the same frame.
    target : array (3,) or (N, 3), optional
        A reference (x [m], y [m], theta [rad]) of its own for every step of the horizon (the
        trail's point, ``platoon.reference = "trail"``), or one per step (the references a
        predecessor's plan gives, :func:`plan_reference`), in place of the point d_des straight
        behind the leader; the safety rows (Eq. 13) stay the leader's.
    guards : array (G, 4), optional
        More safety rows, each ``(k, e_x, e_y, rhs)``: ``e . (p(k+1) - p(t)) <= rhs`` with e a
        unit vector, in the same frame (other robots, obstacles: ``mpc.avoid = "all"``).
    """
    q0 = np.ascontiguousarray(state, dtype=float).reshape(5)
    lead = np.ascontiguousarray(leader, dtype=float)
    N = params.horizon
    if lead.shape != (N, 2):
        raise ValueError(f"leader must have shape ({N}, 2), got {lead.shape}")
    sq = params.weights_sqrt  # sqrt of (Q_x, Q_y, Q_theta, R_L, R_R)
    table, c, finite = compiled().table(q0, lead, params.desired_distance(q0[3:5]), params.safe_distance, sq)
    if not finite:
        raise ValueError("state and leader must be finite")
    if target is not None:
        _retarget(table, c, q0, np.asarray(target, dtype=float), sq)
    rows_e, rows_rhs, rows_step = _rows(table, N, guards)
    return TrackingData(
        q0=q0,
        j0=mode_of(float(q0[2]), params.modes),
        ref=table[:, 0:3],
        e=table[:, 3:5],
        pc=table[:, 5:7],
        lead=lead,
        safety_rhs=table[:, 7],
        c=c,
        rows_e=rows_e,
        rows_rhs=rows_rhs,
        rows_step=rows_step,
    )


def _rows(table: np.ndarray, N: int, guards: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The safety rows (e, rhs, step): the leader's N, then ``guards``' (checked finite).

    Column views either way (of the table, or of one block holding the guards too), so the
    compiled screen sees one memory layout and the paper's rows are not copied every step.
    """
    step = _STEPS[N] if N in _STEPS else np.arange(N, dtype=np.int64)
    if guards is None or len(guards) == 0:
        return table[:, 3:5], table[:, 7], step
    g = np.asarray(guards, dtype=float).reshape(-1, 4)
    if not np.isfinite(g).all() or not ((g[:, 0] >= 0) & (g[:, 0] < N)).all():
        raise ValueError("guards must be finite rows (k, e_x, e_y, rhs) with 0 <= k < N")
    block = np.empty((N + len(g), 3))
    block[:N, 0:2], block[:N, 2] = table[:, 3:5], table[:, 7]
    block[N:, 0:2], block[N:, 2] = g[:, 1:3], g[:, 3]
    return block[:, 0:2], block[:, 2], np.concatenate([step, g[:, 0].astype(np.int64)])


def guards_at(data: TrackingData, k: int) -> list[tuple[np.ndarray, float]]:
    """Step ``k``'s safety rows beyond the leader's, as ``(e, bound)``: ``e . p(k+1) <= bound``.

    In absolute positions of the state's frame (the MIQP formulations' form): the bound is the
    row's right-hand side plus ``e . p(t)``.
    """
    N = len(data.safety_rhs)
    p0 = data.q0[:2]
    return [
        (data.rows_e[r], float(data.rows_rhs[r] + data.rows_e[r] @ p0))
        for r in range(N, len(data.rows_rhs))
        if data.rows_step[r] == k
    ]


#: 0..N-1 per horizon, made once (the leader's rows' steps).
_STEPS = {n: np.arange(n, dtype=np.int64) for n in range(1, 9)}
