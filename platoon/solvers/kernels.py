"""Compiled inner loops of the enumeration (numba): per-sequence work that numpy cannot batch cheaply.

A step of the enumeration touches every reachable mode sequence a few times: its QP data, the
minimum of its cost over the wheel box (a lower bound, and its optimum when that minimiser meets
the other rows), certificates, and after each solved QP a Lagrangian bound.  Per sequence that
is a few dozen flops on arrays of 2N <= 16 entries, where a numpy call costs more than the
arithmetic; compiled loops over the sequences do it at the cost of the arithmetic.  The QPs
themselves stay on ProxSuite (:mod:`platoon.solvers.sequence_qp`).

Every function is pure: arrays in, arrays out.  ``cache=True`` keeps the machine code on disk,
so only the first process on a machine pays for compiling (a few seconds).

Notation as in :mod:`platoon.solvers.enumeration`: sequence ``s`` minimises
``J_s(w) = cc - 2 b_s'w + w'G_s w`` over the wheel box ``lo <= w <= hi`` subject to the heading
rows ``th_lo_s <= th_rows w <= th_hi_s`` and the safety rows ``P_s (wL + wR) <= rhs_n_s``.
"""

from __future__ import annotations

import numba as nb
import numpy as np

__all__ = ["box_min", "screen", "lagrangian_bounds", "farkas_dead", "sequence_rows", "warm_up", "work_arrays"]


#: Status of a sequence after :func:`screen`.
UNREACHABLE, EXACT, OPEN, CERTIFIED, PRUNED = 0, 1, 2, 3, 4


@nb.njit(cache=True, nogil=True)
def _reduced_solve(G, rhs, free, out, L):  # pragma: no cover - compiled
    """Solve ``G_FF y = rhs_F`` by Cholesky (G positive definite) into ``out[F]``."""
    n = G.shape[0]
    idx = np.empty(n, dtype=np.int64)
    m = 0
    for i in range(n):
        if free[i]:
            idx[m] = i
            m += 1
    for a in range(m):
        for c in range(a + 1):
            s = G[idx[a], idx[c]]
            for k in range(c):
                s -= L[a, k] * L[c, k]
            if a == c:
                L[a, a] = np.sqrt(max(s, 1e-300))
            else:
                L[a, c] = s / L[c, c]
    y = np.empty(m)
    for a in range(m):
        s = rhs[idx[a]]
        for k in range(a):
            s -= L[a, k] * y[k]
        y[a] = s / L[a, a]
    for a in range(m - 1, -1, -1):
        s = y[a]
        for k in range(a + 1, m):
            s -= L[k, a] * y[k]
        y[a] = s / L[a, a]
    for a in range(m):
        out[idx[a]] = y[a]


# Over 80 lines on purpose (a compiled kernel): one loop in one written order; split into
# functions, numba's inlining may reorder the floating-point work, and the answers must keep
# their bits on every CPU (tests/solvers/test_any_cpu.py).
@nb.njit(cache=True, nogil=True)
def box_min(G, b, lo, hi, x):  # pragma: no cover - compiled
    """Minimise ``x'Gx - 2b'x`` over ``lo <= x <= hi`` (G positive definite) into ``x``.

    A primal active-set method from the clipped unconstrained minimiser: step towards the
    minimiser on the free variables until a bound blocks (fix it), and at a stationary point
    free the fixed variable whose gradient points most into the box; finite for a strictly
    convex QP.  Returns ``(kkt, bound)``: whether the KKT conditions were verified, and a lower
    bound on the minimum of ``cc - 2b'x + x'Gx`` less ``cc`` that is exact at the minimiser
    (the linearisation at the final point minimised over the box: valid for any point, by
    convexity, so an iteration cut short still gives a bound).
    """
    n = b.shape[0]
    L = np.empty((n, n))
    free = np.ones(n, dtype=np.bool_)
    y = np.empty(n)
    _reduced_solve(G, b, free, y, L)
    inside = True
    for i in range(n):
        if y[i] < lo:
            x[i] = lo
            free[i] = False
            inside = False
        elif y[i] > hi:
            x[i] = hi
            free[i] = False
            inside = False
        else:
            x[i] = y[i]
    scale = 0.0
    for i in range(n):
        scale = max(scale, abs(b[i]))
    tol_g = 1e-10 * scale + 1e-300
    kkt = inside
    rhs = np.empty(n)
    g = np.empty(n)
    if not inside:
        for _ in range(4 * n + 8):
            # The equality-constrained minimiser on the free set, fixed variables as they are.
            for i in range(n):
                if free[i]:
                    s = b[i]
                    for j in range(n):
                        if not free[j]:
                            s -= G[i, j] * x[j]
                    rhs[i] = s
            _reduced_solve(G, rhs, free, y, L)
            alpha, block = 1.0, -1
            for i in range(n):
                if free[i]:
                    d = y[i] - x[i]
                    if d < 0.0 and x[i] + d < lo:
                        t = (lo - x[i]) / d
                        if t < alpha:
                            alpha, block = t, i
                    elif d > 0.0 and x[i] + d > hi:
                        t = (hi - x[i]) / d
                        if t < alpha:
                            alpha, block = t, i
            for i in range(n):
                if free[i]:
                    x[i] += alpha * (y[i] - x[i])
            if block >= 0:
                x[block] = lo if y[block] < x[block] else hi
                x[block] = min(max(x[block], lo), hi)
                free[block] = False
                continue
            # Stationary on the free set: the fixed variable pulling hardest inwards is freed.
            worst, pick = tol_g, -1
            for i in range(n):
                if not free[i]:
                    s = -b[i]
                    for j in range(n):
                        s += G[i, j] * x[j]
                    inward = -s if x[i] <= lo else s  # > 0: the cost falls moving inwards
                    if inward > worst:
                        worst, pick = inward, i
            if pick < 0:
                kkt = True
                break
            free[pick] = True
    # f(x) + min over the box of grad f(x)'(z - x), with f = x'Gx - 2b'x.
    f = 0.0
    for i in range(n):
        s = -b[i]
        for j in range(n):
            s += G[i, j] * x[j]
        g[i] = 2.0 * s
        f += x[i] * (s - b[i])
    step = 0.0
    for i in range(n):
        step += min(g[i] * (lo - x[i]), g[i] * (hi - x[i]))
    return kkt, f + step


# Over 80 lines on purpose (a compiled kernel), for the reason box_min gives; it also runs once
# per sequence of a step, where a call per stage would cost more than the stage.
@nb.njit(cache=True, nogil=True)
def screen(
    G,
    Mt,
    dirs,
    th_lo0,
    th_hi0,
    phi_lo,
    phi_hi,
    th_rows,
    th_norm,
    c,
    e,
    rhs,
    step,
    phi,
    lo,
    hi,
    tol,
    prev,
    out,
):  # pragma: no cover - compiled
    """One step's data and box bounds for every sequence of a family, and what is left to solve.

    Parameters
    ----------
    G, Mt : (S, n, n), (S, n, 5N)
        The family's Hessians and transposed least-squares matrices.
    dirs : (S, N, N, 2)
        ``h T[k, i] (cos, sin)`` of sequence ``s``'s mode at step ``i``.
    th_lo0, th_hi0 : (S, N-1)
        Region bounds of the heading rows relative to the measured mode's centre.
    phi_lo, phi_hi : (S,)
        The headings (relative to the mode's centre) from which each sequence is reachable.
    th_rows, th_norm : (N-1, n), (N-1,)
        Unit heading rows and their original norms.
    c, e, rhs, step : (5N,), (R, 2), (R,), (R,)
        The step's least-squares right-hand side and its R safety rows of Eq. 13's form: unit
        vectors towards what is guarded against, bounds, and the prediction step of each (the
        paper's R = N rows, one per step, are ``step = 0..N-1``).
    phi : float
        theta(t) minus the centre of its mode [rad].
    lo, hi, tol : float
        Wheel limits [rad/s] and the feasibility tolerance.
    prev : int
        Index of the previous step's shifted sequence, or -1; it goes first among the open ones.
    out : tuple
        ``(b, P, rhs_n, tlo, thi, w, lb, status, order)``, arrays for S sequences, overwritten
        (returning fresh arrays would cost more than the arithmetic at small N): per sequence
        ``b = Mt c``, unit safety rows, their bounds, shifted heading bounds, the box minimiser
        and a lower bound of its QP, and its status (:data:`EXACT`: the box minimiser meets
        every row, so it is the QP's optimum; :data:`OPEN`: needs a QP; :data:`CERTIFIED`: a
        safety row is out of the box's reach; :data:`PRUNED`: its bound cannot beat the best
        exact one); ``order[:m]`` the open sequences by bound (``prev`` first).

    Returns
    -------
    best, m : int
        The best exact sequence (-1: none) and the number of open ones.
    cc : float
        ``c'c``, the cost's constant.
    """
    b, P, rhs_n, tlo, thi, w, lb, status, order = out
    S, n, _ = G.shape
    N = dirs.shape[1]
    R = e.shape[0]
    cc = 0.0
    for i in range(c.shape[0]):
        cc += c[i] * c[i]
    best, best_cost = -1, np.inf
    for s in range(S):
        status[s] = UNREACHABLE
        lb[s] = np.inf
        if not (phi >= phi_lo[s] and phi <= phi_hi[s]):
            continue
        for i in range(n):
            acc = 0.0
            for j in range(c.shape[0]):
                acc += Mt[s, i, j] * c[j]
            b[s, i] = acc
        for k in range(N - 1):
            tlo[s, k] = th_lo0[s, k] - phi / th_norm[k]
            thi[s, k] = th_hi0[s, k] - phi / th_norm[k]
        for k in range(R):
            sq = 0.0
            ks = step[k]
            for i in range(N):
                v = dirs[s, ks, i, 0] * e[k, 0] + dirs[s, ks, i, 1] * e[k, 1]
                P[s, k, i] = v
                sq += v * v
            norm = max(np.sqrt(2.0 * sq), 1e-300)
            for i in range(N):
                P[s, k, i] /= norm
            rhs_n[s, k] = rhs[k] / norm
        kkt, bound = box_min(G[s], b[s], lo, hi, w[s])
        lb[s] = cc + bound
        exact = kkt
        for k in range(R):
            if not exact:
                break
            acc = 0.0
            for i in range(N):
                acc += P[s, k, i] * (w[s, 2 * i] + w[s, 2 * i + 1])
            exact = acc <= rhs_n[s, k] + tol
        for k in range(N - 1):
            if not exact:
                break
            acc = 0.0
            for i in range(n):
                acc += th_rows[k, i] * w[s, i]
            exact = tlo[s, k] - tol <= acc <= thi[s, k] + tol
        if exact:
            status[s] = EXACT
            # Its cost at its own point, an attained value (the bound may sit a rounding below).
            f = cc
            for i in range(n):
                acc = -2.0 * b[s, i]
                for j in range(n):
                    acc += G[s, i, j] * w[s, j]
                f += w[s, i] * acc
            lb[s] = f
            if f < best_cost:
                best, best_cost = s, f
        else:
            status[s] = OPEN
    bar = best_cost - 1e-12 * max(1.0, abs(best_cost)) if best >= 0 else np.inf
    m = 0
    for s in range(S):
        if status[s] != OPEN:
            continue
        if not lb[s] < bar:
            status[s] = PRUNED
            continue
        for k in range(R):
            reach = 0.0
            for i in range(N):
                reach += 2.0 * min(P[s, k, i] * lo, P[s, k, i] * hi)
            if reach > rhs_n[s, k] + tol:
                status[s] = CERTIFIED
                break
        if status[s] == OPEN:
            m += 1
    if m == 0:
        return best, 0, cc
    idx = np.empty(m, dtype=np.int64)
    m = 0
    for s in range(S):
        if status[s] == OPEN:
            idx[m] = s
            m += 1
    # By bound, ties in index order: a stable insertion sort (m is small), the order a stable
    # argsort gives, without the seconds numba spends compiling one on a cold cache.
    for q in range(1, m):
        s, key = idx[q], lb[idx[q]]
        j = q - 1
        while j >= 0 and lb[idx[j]] > key:
            idx[j + 1] = idx[j]
            j -= 1
        idx[j + 1] = s
    placed = prev >= 0 and status[prev] == OPEN
    j = 0
    if placed:
        order[0] = prev
        j = 1
    for q in range(m):
        if not (placed and idx[q] == prev):
            order[j] = idx[q]
            j += 1
    return best, m, cc


@nb.njit(cache=True, nogil=True)
def sequence_rows(th_rows, P, rhs_n, tlo, thi, big):  # pragma: no cover - compiled
    """One sequence's constraint rows ``lo <= C w <= hi``: heading rows, then safety rows.

    ``P`` (R, N), ``rhs_n`` (R,), ``tlo``, ``thi`` (N-1,) are that sequence's rows of
    :func:`screen`'s outputs; ``big`` stands for "no bound".
    """
    R, N = P.shape
    n = 2 * N
    C = np.zeros((N - 1 + R, n))
    lo = np.empty(N - 1 + R)
    hi = np.empty(N - 1 + R)
    for k in range(N - 1):
        for i in range(n):
            C[k, i] = th_rows[k, i]
        lo[k] = tlo[k]
        hi[k] = thi[k]
    for k in range(R):
        for i in range(N):
            C[N - 1 + k, 2 * i] = P[k, i]
            C[N - 1 + k, 2 * i + 1] = P[k, i]
        lo[N - 1 + k] = -big
        hi[N - 1 + k] = rhs_n[k]
    return C, lo, hi


@nb.njit(cache=True, nogil=True)
def lagrangian_bounds(nu, queue, G, b, cc, P, rhs_n, tlo, thi, th_rows, lo, hi, lb):  # pragma: no cover
    """Raise ``lb[queue]`` to each sequence's Lagrangian bound for row multipliers ``nu``.

    ``nu`` (N-1+R,) holds the heading rows' multipliers (signed: positive at the upper edge) and
    the R safety rows' (negative parts dropped).  For every sequence ``t`` the Lagrangian
    ``J_t(w) + nu'(C_t w - bound)`` minimised over the wheel box is at most ``t``'s QP optimum
    (weak duality, any such multipliers); that minimum is found by :func:`box_min`.
    """
    n = b.shape[1]
    R, N = P.shape[1], P.shape[2]
    bb = np.empty(n)
    x = np.empty(n)
    for q in range(queue.shape[0]):
        t = queue[q]
        const = 0.0
        for i in range(n):
            bb[i] = b[t, i]
        for k in range(N - 1):
            v = nu[k]
            for i in range(n):
                bb[i] -= 0.5 * v * th_rows[k, i]
            const += thi[t, k] * v if v > 0.0 else tlo[t, k] * v
        for k in range(R):
            v = max(nu[N - 1 + k], 0.0)
            if v == 0.0:
                continue
            for i in range(N):
                bb[2 * i] -= 0.5 * v * P[t, k, i]
                bb[2 * i + 1] -= 0.5 * v * P[t, k, i]
            const += rhs_n[t, k] * v
        _, bound = box_min(G[t], bb, lo, hi, x)
        value = cc + bound - const
        if value > lb[t]:
            lb[t] = value


@nb.njit(cache=True, nogil=True)
def farkas_dead(y, queue, P, rhs_n, tlo, thi, th_rows, lo, hi, tol):  # pragma: no cover - compiled
    """Which sequences ``queue`` the row weights ``y`` (N-1+R,) prove infeasible.

    With ``v(w) = sum_{y>0} y (C w - upper) + sum_{y<0} |y| (lower - C w)``, a weighted sum of
    violations, ``min over the box of v > tol * |y|_1`` means every wheel speed in the box breaks
    some row by more than the tolerance: a proof, whatever ``y``.  Safety rows have no lower
    bound, so their negative weights are dropped.
    """
    R, N = P.shape[1], P.shape[2]
    n = 2 * N
    ys = y.copy()
    for k in range(N - 1, N - 1 + R):
        ys[k] = max(ys[k], 0.0)
    norm1 = 0.0
    for k in range(N - 1 + R):
        norm1 += abs(ys[k])
    coef = np.empty(n)
    dead = np.zeros(queue.shape[0], dtype=np.bool_)
    for q in range(queue.shape[0]):
        t = queue[q]
        value = 0.0
        for i in range(n):
            coef[i] = 0.0
        for k in range(N - 1):
            v = ys[k]
            for i in range(n):
                coef[i] += v * th_rows[k, i]
            value -= thi[t, k] * v if v > 0.0 else tlo[t, k] * v
        for k in range(R):
            v = ys[N - 1 + k]
            for i in range(N):
                coef[2 * i] += v * P[t, k, i]
                coef[2 * i + 1] += v * P[t, k, i]
            value -= rhs_n[t, k] * v
        for i in range(n):
            value += min(coef[i] * lo, coef[i] * hi)
        dead[q] = value > tol * norm1
    return dead


def work_arrays(S: int, N: int, R: int | None = None) -> tuple[np.ndarray, ...]:
    """:func:`screen`'s output arrays for S sequences of horizon N, R safety rows (default N)."""
    n = 2 * N
    R = N if R is None else R
    return (
        np.zeros((S, n)),
        np.zeros((S, R, N)),
        np.zeros((S, R)),
        np.zeros((S, N - 1)),
        np.zeros((S, N - 1)),
        np.zeros((S, n)),
        np.zeros(S),
        np.zeros(S, dtype=np.int8),
        np.zeros(S, dtype=np.int64),
    )


_warmed = False


def warm_up() -> None:
    """Load (or, the first time on a machine, compile) every kernel, once per process.

    Called when a solver is built, so the first step of a realtime run does not pay for it.  The
    arguments have the types and memory layouts of the real calls (the safety rows column views
    of one table, as :func:`platoon.problem.tracking.tracking_data` makes them), since numba
    compiles one version per layout.
    """
    global _warmed
    if _warmed:
        return
    N, n, S = 2, 4, 1
    G = np.eye(n)[None].copy()
    table = np.zeros((N, 8))
    table[:, 3] = 1.0
    th_rows = np.zeros((N - 1, n))
    out = work_arrays(S, N)
    e, rhs = table[:, 3:5], table[:, 7]
    screen(
        G,
        np.zeros((S, n, 5 * N)),
        np.ones((S, N, N, 2)),
        np.zeros((S, N - 1)),
        np.zeros((S, N - 1)),
        np.zeros(S),
        np.zeros(S),
        th_rows,
        np.ones(N - 1),
        np.zeros(5 * N),
        e,
        rhs,
        np.arange(N, dtype=np.int64),
        0.0,
        -1.0,
        1.0,
        1e-9,
        -1,
        out,
    )
    b, P, rhs_n, tlo, thi, _, lb, _, _ = out
    queue = np.zeros(1, dtype=np.int64)
    sequence_rows(th_rows, P[0], rhs_n[0], tlo[0], thi[0], 1e20)
    lagrangian_bounds(np.zeros(2 * N - 1), queue, G, b, 0.0, P, rhs_n, tlo, thi, th_rows, -1.0, 1.0, lb)
    farkas_dead(np.zeros(2 * N - 1), queue, P, rhs_n, tlo, thi, th_rows, -1.0, 1.0, 1e-9)
    _warmed = True
