"""Compiled per-step arithmetic of the controller (numba): the tracking table and the roll-out.

A few dozen flops per step each, where Python or numpy calls cost more than the arithmetic.
Imported lazily (:func:`platoon.problem.tracking.compiled`): importing numba takes a noticeable
part of a second, which a process that never solves (the CLI's other commands, the world, the camera)
should not pay.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from platoon.problem import model

__all__ = ["table", "roll"]

# Eq. 5's mode rule and linearisation heading, compiled from their one definition in model.py.
# numba's cache notices edits to this file only: tests/problem/test_model.py checks roll's modes
# against model.mode_of, so a stale cache after an edit of model.py fails there.
_mode_of = nb.njit(inline="always")(model.mode_of)
_mode_angle = nb.njit(inline="always")(model.mode_angle)


@nb.njit(cache=True, nogil=True)
def table(q0, lead, back_e, back_c, sq):  # pragma: no cover - compiled
    """Per leader point, the row (p_e, theta_e, e, p_c, e . (p_c - p)); the cost's c; all finite.

    Compiled: a few dozen flops per step, where Python or numpy calls would cost more.
    """
    N = lead.shape[0]
    x0, y0, th0 = q0[0], q0[1], q0[2]
    rows = np.empty((N, 8))
    c = np.zeros(5 * N)
    # Loops, not np.isfinite(...).all(): numba compiles array expressions for seconds.
    for i in range(q0.shape[0]):
        if not np.isfinite(q0[i]):
            return rows, c, False
    for k in range(N):
        for i in range(lead.shape[1]):
            if not np.isfinite(lead[k, i]):
                return rows, c, False
    for k in range(N):
        dx, dy = lead[k, 0] - x0, lead[k, 1] - y0
        dist = np.hypot(dx, dy)
        if dist >= 1e-9:
            ex, ey = dx / dist, dy / dist
        else:
            ex, ey = np.cos(th0), np.sin(th0)
        the = np.arctan2(ey, ex)
        # Unwrap to within pi of the *current* heading (docs/design.md, "Reference and safety point").
        the = th0 + (the - th0 + np.pi) % (2 * np.pi) - np.pi
        pex, pey = lead[k, 0] - back_e * ex, lead[k, 1] - back_e * ey
        pcx, pcy = lead[k, 0] - back_c * ex, lead[k, 1] - back_c * ey
        rows[k, 0], rows[k, 1], rows[k, 2] = pex, pey, the
        rows[k, 3], rows[k, 4], rows[k, 5], rows[k, 6] = ex, ey, pcx, pcy
        rows[k, 7] = ex * (pcx - x0) + ey * (pcy - y0)
        c[5 * k] = sq[0] * (pex - x0)
        c[5 * k + 1] = sq[1] * (pey - y0)
        c[5 * k + 2] = sq[2] * (the - th0)
    c[3], c[4] = sq[3] * q0[3], sq[4] * q0[4]  # u(0) = omega(0) - omega(t-1)
    return rows, c, True


@nb.njit(cache=True, nogil=True)
def roll(q0, omega, fixed, h, k_th, L):  # pragma: no cover - compiled
    """The PWA model's states (N+1, 3) from ``q0`` under ``omega`` (N, 2), the modes, u = du.

    Each step's mode is ``fixed[k]`` when ``fixed`` is given, else the one holding its heading
    (:func:`platoon.problem.model.mode_of`); ``du[k] = omega[k] - omega[k-1]`` with
    ``omega[-1] = q0[3:5]``.  Compiled: a few flops per step.
    """
    N = omega.shape[0]
    states = np.empty((N + 1, 3))
    seq = np.empty(N, dtype=np.int64)
    du = np.empty((N, 2))
    du[0, 0], du[0, 1] = omega[0, 0] - q0[3], omega[0, 1] - q0[4]
    for k in range(1, N):
        du[k, 0], du[k, 1] = omega[k, 0] - omega[k - 1, 0], omega[k, 1] - omega[k - 1, 1]
    x, y, th = q0[0], q0[1], q0[2]
    states[0, 0], states[0, 1], states[0, 2] = x, y, th
    for k in range(N):
        if fixed.shape[0] > 0:
            j = fixed[k]
        else:
            j = _mode_of(th, L)
        seq[k] = j
        a = _mode_angle(j, L)
        v = h * (omega[k, 0] + omega[k, 1])
        x, y, th = x + v * np.cos(a), y + v * np.sin(a), th + k_th * (omega[k, 1] - omega[k, 0])
        states[k + 1, 0], states[k + 1, 1], states[k + 1, 2] = x, y, th
    return states, seq, du
