"""Robot models: kinematics (Eq. 4), PWA (Eq. 5), augmented (Eq. 6) and MLD (Eqs. 1, 2, 7) forms.

Conventions (docs/design.md): mode ``i = 1..L`` is linearised at ``theta_i = (2*pi*i - L*pi)/L`` and
holds on ``Omega_i = [theta_i - pi/L, theta_i + pi/L)``.  Along a prediction horizon the heading
is not wrapped, so modes are addressed by an *extended* index ``j`` (any integer): region
``[theta_j - pi/L, theta_j + pi/L)`` with the same formula for ``theta_j``; its paper index is
``(j - 1) mod L + 1``.  Everything here is pure numpy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "unicycle_rates",
    "wheel_speeds",
    "exact_step",
    "euler_step",
    "mode_angle",
    "mode_region",
    "inner_region",
    "step_gains",
    "mode_of",
    "paper_index",
    "pwa_input_matrix",
    "pwa_step",
    "augmented_matrices",
    "max_heading_step",
    "max_mode_jump",
    "MLDStep",
    "mld_step",
]


def unicycle_rates(r: float, l: float, omega_l: float, omega_r: float) -> tuple[float, float]:
    """Forward speed [m/s] and yaw rate [rad/s] for wheel speeds [rad/s] (Eq. 4)."""
    return 0.5 * r * (omega_l + omega_r), r / l * (omega_r - omega_l)


def wheel_speeds(r: float, l: float, v: float, w: float) -> tuple[float, float]:
    """Wheel speeds (omega_L, omega_R) [rad/s] for forward speed ``v`` [m/s] and yaw rate ``w`` [rad/s].

    The inverse of :func:`unicycle_rates` (a ``geometry_msgs/Twist``'s ``linear.x`` and ``angular.z``).
    """
    return (v - 0.5 * l * w) / r, (v + 0.5 * l * w) / r


def step_gains(r: float, l: float, Ts: float) -> tuple[float, float]:
    """(h, k) of one step of Ts [s]: h (omega_L + omega_R) [m] forward, k (omega_R - omega_L) [rad] turned.

    Eq. 4's r/2 and r/l times the step, written once for every model and solver that steps.
    """
    return 0.5 * r * Ts, r / l * Ts


def exact_step(pose: np.ndarray, omega: np.ndarray, dt: float, r: float, l: float) -> np.ndarray:
    """Integrate Eq. 4 exactly over ``dt`` [s] with wheel speeds ``omega`` held constant.

    Parameters
    ----------
    pose : array (3,)
        (x [m], y [m], theta [rad]).
    omega : array (2,)
        (omega_L, omega_R) [rad/s].
    """
    x, y, th = float(pose[0]), float(pose[1]), float(pose[2])
    return np.array(exact_pose(x, y, th, float(omega[0]), float(omega[1]), dt, r, l))


def exact_pose(
    x: float, y: float, th: float, omega_l: float, omega_r: float, dt: float, r: float, l: float
) -> tuple[float, float, float]:
    """:func:`exact_step` on Python floats: the pose (x, y, theta) after ``dt`` [s]."""
    v, w = unicycle_rates(r, l, omega_l, omega_r)
    dth = w * dt
    if abs(dth) < 1e-9:
        # Second-order expansion avoids 0/0; the arc is a straight chord to 1e-18.
        mid = th + 0.5 * dth
        return x + v * dt * math.cos(mid), y + v * dt * math.sin(mid), th + dth
    return (
        x + v / w * (math.sin(th + dth) - math.sin(th)),
        y - v / w * (math.cos(th + dth) - math.cos(th)),
        th + dth,
    )


def euler_step(pose: np.ndarray, omega: np.ndarray, dt: float, r: float, l: float) -> np.ndarray:
    """One forward-Euler step of Eq. 4."""
    v, w = unicycle_rates(r, l, float(omega[0]), float(omega[1]))
    th = float(pose[2])
    return np.array([pose[0] + v * dt * math.cos(th), pose[1] + v * dt * math.sin(th), th + w * dt])


def mode_angle(j: int | np.ndarray, modes: int) -> float | np.ndarray:
    """Linearisation heading theta_j [rad] of (extended) mode ``j``."""
    return (2.0 * np.pi * j - modes * np.pi) / modes


def mode_region(j: int, modes: int) -> tuple[float, float]:
    """Heading interval [lo, hi) [rad] of (extended) mode ``j``."""
    c = float(mode_angle(j, modes))
    half = math.pi / modes
    return c - half, c + half


def inner_region(j: int, modes: int, margin: float) -> tuple[float, float]:
    """:func:`mode_region` of ``j`` shrunk by ``margin`` [rad] from each edge.

    The closed interval a predicted heading theta(k), k >= 1, is held to: half-open cells as
    closed constraints (``MPCParams.cell_margin``).
    """
    lo, hi = mode_region(j, modes)
    return lo + margin, hi - margin


def mode_of(theta: float, modes: int) -> int:
    """Extended mode index whose region holds ``theta`` (no wrapping: any real heading)."""
    return math.floor((theta * modes + (modes + 1) * math.pi) / (2.0 * math.pi))


def paper_index(j: int | np.ndarray, modes: int) -> int | np.ndarray:
    """Paper index 1..L of extended mode ``j``."""
    return (j - 1) % modes + 1


def pwa_input_matrix(j: int, modes: int, Ts: float, r: float, l: float) -> np.ndarray:
    """B_i of Eq. 5 for (extended) mode ``j``: 3x2, maps (omega_L, omega_R) to a pose step."""
    c = mode_angle(j, modes)
    h, k = step_gains(r, l, Ts)
    return np.array([[h * math.cos(c), h * math.cos(c)], [h * math.sin(c), h * math.sin(c)], [-k, k]])


def pwa_step(pose: np.ndarray, omega: np.ndarray, modes: int, Ts: float, r: float, l: float) -> np.ndarray:
    """One step of the PWA model (Eq. 5) in the mode that holds the current heading."""
    B = pwa_input_matrix(mode_of(float(pose[2]), modes), modes, Ts, r, l)
    return np.asarray(pose, dtype=float) + B @ np.asarray(omega, dtype=float)


def augmented_matrices(j: int, modes: int, Ts: float, r: float, l: float) -> tuple[np.ndarray, np.ndarray]:
    """A_i, B'_i of Eq. 6 on q = (x, y, theta, omega_L(t-1), omega_R(t-1)), u = delta omega."""
    B = pwa_input_matrix(j, modes, Ts, r, l)
    A = np.eye(5)
    A[:3, 3:] = B
    Bp = np.vstack([B, np.eye(2)])
    return A, Bp


def max_heading_step(Ts: float, r: float, l: float, omega_min: float, omega_max: float) -> float:
    """Largest |delta theta| [rad] in one step within the wheel limits."""
    return Ts * r / l * (omega_max - omega_min)


def max_mode_jump(modes: int, Ts: float, r: float, l: float, omega_min: float, omega_max: float) -> int:
    """Largest mode-index change m in one step: ceil(dtheta_max * L / (2 pi)) (docs/design.md)."""
    return max(1, math.ceil(max_heading_step(Ts, r, l, omega_min, omega_max) * modes / (2 * math.pi)))


@dataclass(frozen=True)
class MLDStep:
    """One prediction step of the MLD form (Eqs. 1, 2) for a set of candidate modes.

    ``q(k+1) = A q(k) + B1 u(k) + B2 delta(k) + B3 z(k)`` and
    ``E2 delta(k) + E3 z(k) <= E1 u(k) + E4 q(k) + E5`` with binaries ``delta`` (one per
    candidate, exactly one set) and ``z = delta_j * P_j (omega(t-1) + u)`` where ``P_j`` is the
    position part of B_j (the heading row of B_j is the same in every mode, so it sits in A, B1).
    Big-M values come from ``theta_range`` (the reachable headings at this step) and the wheel
    limits, so they are as tight as the data allow.

    Attributes
    ----------
    candidates : tuple of int
        Extended mode indices, in the order of ``delta``; z holds 2 entries per candidate.
    """

    candidates: tuple[int, ...]
    A: np.ndarray
    B1: np.ndarray
    B2: np.ndarray
    B3: np.ndarray
    E1: np.ndarray
    E2: np.ndarray
    E3: np.ndarray
    E4: np.ndarray
    E5: np.ndarray


def mld_step(
    candidates: tuple[int, ...],
    theta_range: tuple[float, float],
    modes: int,
    Ts: float,
    r: float,
    l: float,
    omega_min: float,
    omega_max: float,
    margin: float = 0.0,
) -> MLDStep:
    """Build the MLD matrices of one step for the given candidate modes.

    Parameters
    ----------
    candidates : tuple of int
        Extended mode indices that the heading may be in at this step.
    theta_range : (float, float)
        Interval [rad] known to contain theta(k); sizes the big-M of the region constraints.
    omega_min, omega_max : float
        Wheel limits [rad/s] (they bound omega = omega(t-1) + u, sizing the big-M of z).
    margin : float
        The heading must stay this far [rad] inside the chosen mode's cell (half-open cells
        as closed constraints; see ``MPCParams.cell_margin``).
    """
    nd = len(candidates)
    nz = 2 * nd
    h, k = step_gains(r, l, Ts)
    Bth = np.array([-k, k])
    A = np.eye(5)
    A[2, 3:] = Bth
    B1 = np.zeros((5, 2))
    B1[2] = Bth
    B1[3:] = np.eye(2)
    B2 = np.zeros((5, nd))
    B3 = np.zeros((5, nz))
    for c in range(nd):
        B3[0, 2 * c] = 1.0
        B3[1, 2 * c + 1] = 1.0
    Mz = h * 2.0 * max(abs(omega_min), abs(omega_max)) * 1.01 + 1e-9
    rows_e1, rows_e2, rows_e3, rows_e4, rows_e5 = [], [], [], [], []

    def row(
        e1: np.ndarray | None = None,
        e2: np.ndarray | None = None,
        e3: np.ndarray | None = None,
        e4: np.ndarray | None = None,
        e5: float = 0.0,
    ) -> None:
        rows_e1.append(np.zeros(2) if e1 is None else e1)
        rows_e2.append(np.zeros(nd) if e2 is None else e2)
        rows_e3.append(np.zeros(nz) if e3 is None else e3)
        rows_e4.append(np.zeros(5) if e4 is None else e4)
        rows_e5.append(e5)

    ones = np.ones(nd)
    row(e2=ones, e5=1.0)  # sum(delta) <= 1
    row(e2=-ones, e5=-1.0)  # sum(delta) >= 1
    th_lo, th_hi = theta_range
    for c, j in enumerate(candidates):
        lo, hi = inner_region(j, modes, margin)
        M_lo = max(0.0, lo - th_lo) + 1.0
        M_hi = max(0.0, th_hi - hi) + 1.0
        unit = np.zeros(nd)
        unit[c] = 1.0
        e4_th = np.zeros(5)
        e4_th[2] = 1.0
        # delta_j = 1 -> theta >= lo:  M delta_j <= theta - lo + M
        row(e2=M_lo * unit, e4=e4_th, e5=M_lo - lo)
        # delta_j = 1 -> theta <= hi:  M delta_j <= -theta + hi + M
        row(e2=M_hi * unit, e4=-e4_th, e5=M_hi + hi)
        ang = mode_angle(j, modes)
        P = h * np.array([[math.cos(ang), math.cos(ang)], [math.sin(ang), math.sin(ang)]])
        for a in range(2):
            ez = np.zeros(nz)
            ez[2 * c + a] = 1.0
            e4_w = np.zeros(5)
            e4_w[3:] = P[a]
            row(e2=-Mz * unit, e3=ez)  # z <= Mz delta
            row(e2=-Mz * unit, e3=-ez)  # -z <= Mz delta
            # z <= P w + Mz (1 - delta);  -z <= -P w + Mz (1 - delta);  w = omega(t-1) + u
            row(e1=P[a], e2=Mz * unit, e3=ez, e4=e4_w, e5=Mz)
            row(e1=-P[a], e2=Mz * unit, e3=-ez, e4=-e4_w, e5=Mz)
    return MLDStep(
        candidates=tuple(int(j) for j in candidates),
        A=A,
        B1=B1,
        B2=B2,
        B3=B3,
        E1=np.array(rows_e1),
        E2=np.array(rows_e2),
        E3=np.array(rows_e3),
        E4=np.array(rows_e4),
        E5=np.array(rows_e5),
    )
