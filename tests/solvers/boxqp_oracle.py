"""An oracle for the solver's box QP (``kernels.box_min``): the batched numpy version it replaced.

``min cc - 2 b'x + x'Gx`` over ``lo <= x <= hi`` for a stack of (G, b), one per mode sequence.
Where the minimiser meets the sequence's other constraints it is that sequence's QP optimum;
everywhere it is a lower bound on it.  Pure numpy.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

__all__ = ["box_qp", "box_qp_patterns", "BoxPatterns", "box_patterns"]

_EYES: dict[int, np.ndarray] = {}
_RANGES: dict[int, np.ndarray] = {}


def box_qp(
    G: np.ndarray,
    b: np.ndarray,
    cc: float,
    lo: float,
    hi: float,
    max_iter: int = 6,
    Ginv: np.ndarray | None = None,
    Kinv: np.ndarray | None = None,
):
    """Batched exact minimisation of ``cc - 2 b'x + x'Gx`` over the box ``lo <= x <= hi``.

    The unconstrained minimisers come first (one batched product with ``Ginv``, or a solve);
    those outside the box go through a primal active-set iteration, all at once: free
    variables that leave the box are fixed at the bound they cross, fixed ones whose gradient
    points inwards are freed.  A result counts only where it satisfies the box QP's KKT
    conditions, which makes it exact; elsewhere the unconstrained minimum is kept as a bound.

    ``Kinv`` (S, 2^n, n, n), if given, holds for each sequence and each set of free variables
    (bit i set: variable i free) the inverse of the reduced system, which saves a batched
    factorisation per iteration.

    Returns
    -------
    x : array (S, n)
        Box-QP minimisers where ``ok``, else the unconstrained minimisers.
    bound : array (S,)
        A lower bound on each sequence's QP (its box-QP optimum where ``ok``).
    ok : array (S,) of bool
        Whether the box-QP optimum was found and verified.
    """
    if Ginv is not None:
        x = (Ginv @ b[..., None])[..., 0]
    else:
        x = np.linalg.solve(G, b[..., None])[..., 0]
    bound = cc - (b * x).sum(axis=1)
    tol_x = 1e-12 * max(1.0, abs(lo), abs(hi))
    ok = (np.abs(x - 0.5 * (lo + hi)) <= 0.5 * (hi - lo) + tol_x).all(axis=1)
    todo = np.flatnonzero(~ok)
    if todo.size == 0:
        return x, bound, ok
    Gt, bt = G[todo], b[todo]
    xt = x[todo]
    n = bt.shape[1]
    eye = _EYES.setdefault(n, np.eye(n))
    bits = 1 << np.arange(n)
    tol_g = 1e-10 * float(np.abs(bt).max()) + 1e-300
    fix_lo, fix_hi = xt < lo, xt > hi
    done = np.zeros(len(todo), dtype=bool)
    live = np.arange(len(todo))  # rows still iterating: a verified row keeps its iterate
    for _ in range(max_iter):
        gl, bl, fl, fh = Gt[live], bt[live], fix_lo[live], fix_hi[live]
        free = ~(fl | fh)
        xfix = lo * fl + hi * fh
        # Fixed rows become identity rows (x_i = bound); their columns move to the right side.
        rhs = np.where(free, bl - (gl @ xfix[..., None])[..., 0], xfix)
        if Kinv is not None:
            xl = (Kinv[todo[live], free @ bits] @ rhs[..., None])[..., 0]
        else:
            K = np.where(free[:, :, None] & free[:, None, :], gl, eye)
            xl = np.linalg.solve(K, rhs[..., None])[..., 0]
        xt[live] = xl
        grad = (gl @ xl[..., None])[..., 0] - bl
        out_lo = free & (xl < lo - tol_x)
        out_hi = free & (xl > hi + tol_x)
        wrong = (fl & (grad < -tol_g)) | (fh & (grad > tol_g))
        settled = ~(out_lo | out_hi | wrong).any(axis=1)
        done[live[settled]] = True
        fix_lo[live] = (fl & ~wrong) | out_lo
        fix_hi[live] = (fh & ~wrong) | out_hi
        live = live[~settled]
        if live.size == 0:
            break
    if done.any():
        rows = todo[done]
        xd = np.minimum(np.maximum(xt[done], lo), hi)
        x[rows] = xd
        ok[rows] = True
        q = (Gt[done] @ xd[..., None])[..., 0]
        bound[rows] = cc + (xd * (q - 2.0 * bt[done])).sum(1)
    return x, bound, ok


@dataclass(frozen=True)
class BoxPatterns:
    """Every active-set pattern of the box QP, as affine maps of b (small n only).

    For each pattern (each variable free, at its lower or at its upper bound) the pattern's
    stationary point and gradient are affine in b: ``x = A b + c``, ``grad = D b + e``.  The
    box QP is strictly convex, so exactly the pattern(s) meeting the KKT conditions give its
    minimiser: one batched product instead of an iteration.  ``AD`` stacks A over D with the
    gradient rows signed (+ at a lower bound, - at an upper one), so every KKT sign test reads
    ``signed gradient >= 0``.
    """

    AD: np.ndarray  # (S, P * 2n, n): one matrix per sequence, so the product is one gemv each
    ce: np.ndarray  # (S, P, 2n)
    free: np.ndarray  # (P, n)

    def take(self, sel: np.ndarray) -> BoxPatterns:
        """The patterns of the sequences ``sel`` only."""
        return BoxPatterns(self.AD[sel], self.ce[sel], self.free)


def box_patterns(G: np.ndarray, lo: float, hi: float, max_n: int = 4) -> BoxPatterns | None:
    """Precompute every active-set pattern of the box QP for sequences of Hessians ``G`` (n <= max_n)."""
    S, n, _ = G.shape
    if n > max_n:
        return None
    codes = np.array(list(itertools.product((0, 1, 2), repeat=n)))  # 0 free, 1 lo, 2 hi
    free, at_lo, at_hi = codes == 0, codes == 1, codes == 2
    xfix = lo * at_lo + hi * at_hi  # (P, n)
    both = free[:, :, None] & free[:, None, :]
    K = np.where(both[None], G[:, None], np.eye(n))  # (S, P, n, n)
    Kinv = np.linalg.inv(K)
    # x = Kinv @ where(free, b - G xfix, xfix): the b-part keeps free rows only.
    A = Kinv * free[None, :, None, :]
    rhs_fix = np.where(free[None], -np.einsum("sij,pj->spi", G, xfix), xfix[None])
    c = (Kinv @ rhs_fix[..., None])[..., 0]
    sign = (at_lo.astype(float) - at_hi)[None, :, :, None]  # (1, P, n, 1)
    D = sign * (G[:, None] @ A - np.eye(n))
    e = sign[..., 0] * (G[:, None] @ c[..., None])[..., 0]
    AD = np.concatenate([A, D], axis=2).reshape(S, -1, n)
    return BoxPatterns(np.ascontiguousarray(AD), np.concatenate([c, e], axis=2), free)


def box_qp_patterns(bp: BoxPatterns, G: np.ndarray, b: np.ndarray, cc: float, lo: float, hi: float):
    """The box QP of :func:`box_qp` solved by checking every active-set pattern at once."""
    n = b.shape[1]
    XG = (bp.AD @ b[..., None]).reshape(bp.ce.shape) + bp.ce  # (S, P, 2n): x, signed gradient
    X = XG[..., :n]
    tol_x = 1e-12 * max(1.0, abs(lo), abs(hi))
    tol_g = 1e-10 * float(np.abs(b).max()) + 1e-300
    inside = np.abs(X - 0.5 * (lo + hi)) <= 0.5 * (hi - lo) + tol_x
    valid = np.where(bp.free, inside, XG[..., n:] >= -tol_g).all(axis=2)
    pick = valid.argmax(axis=1)
    rows = _RANGES.get(len(b))
    if rows is None:
        rows = _RANGES.setdefault(len(b), np.arange(len(b)))
    ok = valid[rows, pick]
    x = np.minimum(np.maximum(X[rows, pick], lo), hi)
    q = (G @ x[..., None])[..., 0]
    bound = cc + (x * (q - 2.0 * b)).sum(axis=1)
    return x, bound, ok
