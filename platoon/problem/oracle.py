"""An honest price for any backend's answer: the PWA plant run on its wheel speeds, in plain Python.

:func:`resimulate` is an oracle.  It shares no code with what it judges: not the compiled
roll-out and reference of :mod:`platoon.problem.compiled`, not :func:`~platoon.problem.predict.predict`,
not :func:`~platoon.problem.model.mode_of`.  It restates Eqs. 5, 8 and 13 and the reference
(docs/design.md) in scalar Python arithmetic, so that a wrong kernel fails its own check.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from platoon.problem.params import MPCParams

__all__ = ["Resimulated", "resimulate"]


@dataclass(frozen=True)
class Resimulated:
    """What a wheel-speed sequence really does under the PWA model's own mode rule.

    Attributes
    ----------
    cost : float
        J of Eq. 8, constants included, along the re-simulated states.
    sequence : tuple of int
        The extended mode that holds each theta(k) (half-open cells), k = 0..N-1.
    violation : float
        The largest violation of Eq. 12 [rad/s] or Eq. 13 [m] (0 when every constraint holds).
    """

    cost: float
    sequence: tuple[int, ...]
    violation: float


def _cell(theta: float, modes: int) -> int:
    """The extended mode j whose half-open cell [theta_j - pi/L, theta_j + pi/L) holds ``theta``.

    Found by walking to the cell whose edges hold it, not by a closed formula.
    """
    width = 2.0 * math.pi / modes

    def centre(j: int) -> float:
        return (2.0 * math.pi * j - modes * math.pi) / modes  # Eq. 5's theta_j

    j = round(theta / width + modes / 2.0)
    while theta < centre(j) - width / 2.0:
        j -= 1
    while theta >= centre(j) + width / 2.0:
        j += 1
    return j


def _reference(
    params: MPCParams, q0: Sequence[float], leader: Sequence[Sequence[float]]
) -> list[tuple[float, float, float, float, float, float, float]]:
    """Per horizon step: (p_e x, p_e y, theta_e, e x, e y, p_c x, p_c y), as docs/design.md defines them."""
    x0, y0, th0 = q0[0], q0[1], q0[2]
    v = max(0.0, params.r / 2.0 * (q0[3] + q0[4]))  # speed of the last command, for the time gap
    d_des = params.d_safe + params.margin + params.eps + params.headway * v
    d_c = params.d_safe + params.margin
    rows = []
    for lx, ly in leader:
        dist = math.hypot(lx - x0, ly - y0)
        ex, ey = ((lx - x0) / dist, (ly - y0) / dist) if dist >= 1e-9 else (math.cos(th0), math.sin(th0))
        th_e = math.atan2(ey, ex)
        # Within pi of theta(t), in [-pi, pi) of it: exactly pi away (a leader straight behind)
        # is -pi, as docs/design.md defines it (round() would go either way, half to even).
        th_e -= 2.0 * math.pi * math.floor((th_e - th0 + math.pi) / (2.0 * math.pi))
        rows.append((lx - d_des * ex, ly - d_des * ey, th_e, ex, ey, lx - d_c * ex, ly - d_c * ey))
    return rows


def resimulate(
    params: MPCParams,
    state: Sequence[float],
    leader: Sequence[Sequence[float]],
    omega: Sequence[Sequence[float]],
) -> Resimulated:
    """Run ``omega`` (N, 2) [rad/s] from ``state`` (x, y, theta, omega_L(t-1), omega_R(t-1)) through Eq. 5.

    Each step is taken in the mode whose half-open cell holds its heading, whatever mode
    sequence the backend reported, and priced by Eq. 8 against the reference for ``leader``
    (N, 2) [m]; Eqs. 12 and 13 are checked on the way.
    """
    q0 = [float(v) for v in state]
    lead = [(float(a), float(b)) for a, b in leader]
    w = [(float(a), float(b)) for a, b in omega]
    if len(w) != params.horizon or len(lead) != params.horizon:
        raise ValueError(f"omega and leader must have {params.horizon} rows")
    ref = _reference(params, q0, lead)
    x, y, th = q0[0], q0[1], q0[2]
    last = (q0[3], q0[4])
    cost, violation, sequence = 0.0, 0.0, []
    for k, (wl, wr) in enumerate(w):
        j = _cell(th, params.modes)
        sequence.append(j)
        a = (2.0 * math.pi * j - params.modes * math.pi) / params.modes
        step = params.r / 2.0 * params.Ts * (wl + wr)
        x, y, th = (
            x + step * math.cos(a),
            y + step * math.sin(a),
            th + params.r / params.l * params.Ts * (wr - wl),
        )
        pex, pey, the, ex, ey, pcx, pcy = ref[k]
        q, r = params.Q, params.R
        cost += q[0] * (x - pex) ** 2 + q[1] * (y - pey) ** 2 + q[2] * (th - the) ** 2
        cost += r[0] * (wl - last[0]) ** 2 + r[1] * (wr - last[1]) ** 2
        last = (wl, wr)
        for s in (wl, wr):
            violation = max(violation, s - params.omega_max, params.omega_min - s)
        violation = max(violation, ex * (x - pcx) + ey * (y - pcy))  # Eq. 13
    return Resimulated(cost, tuple(sequence), violation)
