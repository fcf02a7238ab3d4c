"""Fixed-order dense linear algebra (numba) for the answers that must replay on any CPU.

numpy's ``@``, ``np.dot`` and ``np.linalg`` go through OpenBLAS, which picks its kernels per CPU
(and ``OPENBLAS_CORETYPE``): the same product summed in another order, or with fused
multiply-adds, differs in its last bits, and a decision taken from it then differs from a
recording made on another machine.  The loops here sum in one written order, compiled without
fast-math (LLVM neither reorders nor contracts them), so their results are the same wherever
they run.  They serve the per-step path of the enumeration: each sequence's cost, the KKT
polish of its QP's answer, the phase-1 verdict and the family matrices ``M'M``.

Every function is pure; ``cache=True`` keeps the machine code on disk (:mod:`.kernels`).
"""

from __future__ import annotations

import numba as nb
import numpy as np

__all__ = ["gram", "matvec", "quad_cost", "residual_sq", "polish", "warm_up"]

#: A row counts as active when its slack is below this [m, rad, rad/s] ...
_SLACK = 1e-7
#: ... or its multiplier beyond this (scaled cost).
_DUAL = 1e-9


@nb.njit(cache=True, nogil=True)
def gram(M, out):  # pragma: no cover - compiled
    """``out[s] = M[s]' M[s]`` for a stack of matrices (S, m, n), summed over rows in order."""
    S, m, n = M.shape
    for s in range(S):
        for i in range(n):
            for j in range(i, n):
                acc = 0.0
                for k in range(m):
                    acc += M[s, k, i] * M[s, k, j]
                out[s, i, j] = acc
                out[s, j, i] = acc


@nb.njit(cache=True, nogil=True)
def matvec(A, x, out):  # pragma: no cover - compiled
    """``out = A x``, each row summed in column order."""
    for i in range(A.shape[0]):
        acc = 0.0
        for j in range(A.shape[1]):
            acc += A[i, j] * x[j]
        out[i] = acc


@nb.njit(cache=True, nogil=True)
def quad_cost(cc, b, G, x):  # pragma: no cover - compiled
    """``cc - 2 b'x + x'Gx``: a sequence's cost at ``x``."""
    f = cc
    n = x.shape[0]
    for i in range(n):
        acc = -2.0 * b[i]
        for j in range(n):
            acc += G[i, j] * x[j]
        f += x[i] * acc
    return f


@nb.njit(cache=True, nogil=True)
def residual_sq(M, w, c):  # pragma: no cover - compiled
    """``|M w - c|^2``: the cost of Eq. 8 as least squares, constants included."""
    f = 0.0
    for i in range(M.shape[0]):
        acc = -c[i]
        for j in range(M.shape[1]):
            acc += M[i, j] * w[j]
        f += acc * acc
    return f


@nb.njit(cache=True, nogil=True)
def _independent(A, act):  # pragma: no cover - compiled
    """Of the active rows of ``A``, those independent of the ones before them (Gram-Schmidt).

    A row whose part outside the span of the rows kept so far is below 1e-9 of its norm adds no
    constraint that the others do not make (where the targets agree; the feasibility check of
    :func:`polish` catches the rest), so it is left out of the KKT system and its multiplier is 0.
    """
    m, n = A.shape
    basis = np.zeros((n, n))
    keep = np.zeros(m, dtype=np.bool_)
    r = np.empty(n)
    rank = 0
    for i in range(m):
        if not act[i] or rank == n:
            continue
        norm0 = 0.0
        for j in range(n):
            r[j] = A[i, j]
            norm0 += r[j] * r[j]
        for q in range(rank):
            d = 0.0
            for j in range(n):
                d += basis[q, j] * r[j]
            for j in range(n):
                r[j] -= d * basis[q, j]
        norm = 0.0
        for j in range(n):
            norm += r[j] * r[j]
        if norm > 1e-18 * norm0 and norm > 0.0:
            s = np.sqrt(norm)
            for j in range(n):
                basis[rank, j] = r[j] / s
            rank += 1
            keep[i] = True
    return keep


@nb.njit(cache=True, nogil=True)
def _gauss(K, rhs):  # pragma: no cover - compiled
    """Solve ``K y = rhs`` by Gaussian elimination with partial pivoting; (ok, y).

    ``ok`` is False for a singular ``K`` or a solution whose residual exceeds 1e-9 of ``rhs``.
    """
    n = K.shape[0]
    a = K.copy()
    y = rhs.copy()
    for col in range(n):
        piv, big = col, abs(a[col, col])
        for i in range(col + 1, n):
            if abs(a[i, col]) > big:
                piv, big = i, abs(a[i, col])
        if big == 0.0:
            return False, y
        if piv != col:
            for j in range(n):
                a[col, j], a[piv, j] = a[piv, j], a[col, j]
            y[col], y[piv] = y[piv], y[col]
        for i in range(col + 1, n):
            f = a[i, col] / a[col, col]
            if f != 0.0:
                for j in range(col, n):
                    a[i, j] -= f * a[col, j]
                y[i] -= f * y[col]
    for i in range(n - 1, -1, -1):
        acc = y[i]
        for j in range(i + 1, n):
            acc -= a[i, j] * y[j]
        y[i] = acc / a[i, i]
    worst, scale = 0.0, 1e-300
    for i in range(n):
        acc = -rhs[i]
        for j in range(n):
            acc += K[i, j] * y[j]
        worst = max(worst, abs(acc))
        scale = max(scale, abs(rhs[i]))
    return worst <= 1e-9 * scale, y


@nb.njit(cache=True, nogil=True)
def _active_rows(x, z, C, lo, hi, wlo, whi):  # pragma: no cover - compiled
    """All rows ``A = [C; I]`` with their bounds, which are active at ``x``, and which at the top.

    A row is active when its slack is below :data:`_SLACK` or its multiplier in ``z`` (the C
    rows, then the box rows) beyond :data:`_DUAL`.
    """
    n = x.shape[0]
    mc = C.shape[0]
    m = mc + n
    A = np.zeros((m, n))
    lo_all = np.empty(m)
    hi_all = np.empty(m)
    for i in range(mc):
        for j in range(n):
            A[i, j] = C[i, j]
        lo_all[i], hi_all[i] = lo[i], hi[i]
    for i in range(n):
        A[mc + i, i] = 1.0
        lo_all[mc + i], hi_all[mc + i] = wlo[i], whi[i]
    ax = np.empty(m)
    matvec(A, x, ax)
    at_hi = np.empty(m, dtype=np.bool_)
    act = np.empty(m, dtype=np.bool_)
    for i in range(m):
        at_hi[i] = (hi_all[i] - ax[i]) < _SLACK or z[i] > _DUAL
        act[i] = at_hi[i] or (ax[i] - lo_all[i]) < _SLACK or z[i] < -_DUAL
    return A, lo_all, hi_all, at_hi, act


@nb.njit(cache=True, nogil=True)
def polish(x, z, G, b, C, lo, hi, wlo, whi, tol):  # pragma: no cover - compiled
    """Refine a QP answer ``x`` on its active set by one KKT solve: (the answer, polished?).

    The QP is ``min x'Gx - 2b'x`` s.t. ``lo <= C x <= hi`` and ``wlo <= x <= whi``; ``z`` holds
    ProxSuite's multipliers of the C rows then the box rows.  The active rows are enforced as
    equalities, the independent ones only, and the KKT system solved directly.  The candidate
    is kept when it is feasible within ``tol`` and its multipliers have their signs (then it
    meets the KKT conditions, so it *is* the optimum of the convex QP, whatever the approximate
    answer was), or when it costs no more than ``x``.  Only the active set is read off ``x``
    and ``z``: the answer's bits do not depend on the solver's.
    """
    n = x.shape[0]
    A, lo_all, hi_all, at_hi, act = _active_rows(x, z, C, lo, hi, wlo, whi)
    m = A.shape[0]
    # Loops, not flatnonzero or slice assignment: the same values, and numba compiles those
    # (with their error messages) for seconds on a cold cache.
    keep = _independent(A, act)
    rows = np.empty(m, dtype=np.int64)  # the kept rows' indices, in rows[:k]
    k = 0
    for i in range(m):
        if keep[i]:
            rows[k] = i
            k += 1
    K = np.zeros((n + k, n + k))
    rhs = np.zeros(n + k)
    for i in range(n):
        for j in range(n):
            K[i, j] = G[i, j]
        rhs[i] = b[i]
    for q in range(k):
        i = rows[q]
        for j in range(n):
            K[n + q, j] = A[i, j]
            K[j, n + q] = A[i, j]
        rhs[n + q] = hi_all[i] if at_hi[i] else lo_all[i]
    ok, sol = _gauss(K, rhs)
    if not ok:
        return x, False
    cand = np.empty(n)
    for i in range(n):
        cand[i] = min(max(sol[i], wlo[i]), whi[i])
    ac = np.empty(m)
    matvec(A, cand, ac)
    for i in range(m):
        if ac[i] > hi_all[i] + tol or ac[i] < lo_all[i] - tol:
            return x, False
    # G x + A'lam = b: a row at its upper bound needs lam >= 0, at its lower lam <= 0.
    big = abs(b[0])
    for i in range(1, n):
        big = max(big, abs(b[i]))
    tol_lam = 1e-9 * max(big, 1e-300)
    signs = True
    for q in range(k):
        lam = sol[n + q]
        signs = signs and (lam >= -tol_lam if at_hi[rows[q]] else lam <= tol_lam)
    if signs or quad_cost(0.0, b, G, cand) <= quad_cost(0.0, b, G, x):
        return cand, True
    return x, False


_warmed = False


def warm_up() -> None:
    """Load (or compile) every kernel here once per process, with the real calls' argument types."""
    global _warmed
    if _warmed:
        return
    n = 4
    G = np.eye(n)
    x = np.zeros(n)
    C = np.zeros((n - 1, n))
    M = np.zeros((1, 5, n))
    gram(M, np.zeros((1, n, n)))
    matvec(C, x, np.zeros(n - 1))
    quad_cost(0.0, x, G, x)
    residual_sq(M[0], x, np.zeros(5))
    polish(x, np.zeros(2 * n - 1), G, x, C, np.zeros(n - 1), np.zeros(n - 1), x - 1.0, x + 1.0, 1e-9)
    _warmed = True
