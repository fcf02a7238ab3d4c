"""Exact hybrid MPC by mode-sequence enumeration: one small dense QP per sequence on ProxSuite.

For a fixed sequence of (extended) modes the PWA prediction is linear in the wheel speeds, so
each sequence is a convex QP; the minimum over all sequences is the MIQP's optimum.  Speed comes
from doing as little as possible, exactly:

1. *Reachability*: the heading is a 1-D integrator whose increment is boxed independently per
   step, so the set of headings a sequence can reach under its own region constraints is an
   interval computed exactly; only sequences with a non-empty interval at every step are kept.
2. *Batched bounds*: all kept sequences' box-constrained least-squares minima are found at
   once by a batched active-set iteration (:func:`box_qp`), exact where its KKT check passes.
   Each is a lower bound on its QP, and where it meets every other constraint it *is* the QP's
   optimum, with no QP solved.
3. *Certificates*: a step whose safety half-plane cannot be reached by any wheel speeds in the
   box marks the sequence infeasible without a QP.
4. *Best-first*: the remaining sequences are solved in order of their bound (the previous
   step's shifted sequence first), each stopping the search once its bound cannot beat the
   incumbent; each relative sequence keeps its own warm-started ProxSuite workspace.
5. *Infeasible sequences*: a QP that has not converged after a few iterations is settled by a
   phase-1 QP (least worst-case violation), which ProxSuite solves fast either way.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np
import proxsuite

from platoon.model import mode_angle
from platoon.tracking import TrackingData

__all__ = ["SequenceResult", "EnumerationSolver", "relative_sequences"]

_QP = proxsuite.proxqp.dense.QP
_SOLVED = proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED
_INF = 1e20
_EYES: dict[int, np.ndarray] = {}
_RANGES: dict[int, np.ndarray] = {}
_BOX_ITER = 6
_WARM = proxsuite.proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
# Feasible sequence QPs converge in a handful of ProxSuite iterations; one that has not after
# this many is settled by the phase-1 QP below, which is cheap whether feasible or not, instead
# of letting ProxSuite grind to max_iter on an infeasible one.
_QUICK_ITER = 10
# Phase-1 verdict: the least worst-case violation [m, rad] a sequence needs to be feasible.
_PHASE1_TOL = 1e-7


def relative_sequences(horizon: int, jump: int) -> np.ndarray:
    """All mode offsets ``(j1 - j0, ..., j_{N-1} - j0)`` with steps in ``[-jump, jump]``.

    Returns an int array (S, N) whose first column is 0.
    """
    steps = range(-jump, jump + 1)
    rows = [np.concatenate([[0], np.cumsum(d)]) for d in itertools.product(steps, repeat=horizon - 1)]
    return np.array(rows, dtype=int).reshape(-1, horizon)


def box_qp(G: np.ndarray, b: np.ndarray, cc: float, lo: float, hi: float, max_iter: int = 6,
           Ginv: np.ndarray | None = None, Kinv: np.ndarray | None = None):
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
    Gt, bt, xt = G[todo], b[todo], x[todo]
    n = bt.shape[1]
    eye = _EYES.setdefault(n, np.eye(n))
    bits = 1 << np.arange(n)
    tol_g = 1e-10 * float(np.abs(bt).max()) + 1e-300
    fix_lo, fix_hi = xt < lo, xt > hi
    done = np.zeros(len(todo), dtype=bool)
    for _ in range(max_iter):
        free = ~(fix_lo | fix_hi)
        xfix = lo * fix_lo + hi * fix_hi
        # Fixed rows become identity rows (x_i = bound); their columns move to the right side.
        rhs = np.where(free, bt - (Gt @ xfix[..., None])[..., 0], xfix)
        if Kinv is not None:
            xt = (Kinv[todo, free @ bits] @ rhs[..., None])[..., 0]
        else:
            K = np.where(free[:, :, None] & free[:, None, :], Gt, eye)
            xt = np.linalg.solve(K, rhs[..., None])[..., 0]
        grad = (Gt @ xt[..., None])[..., 0] - bt
        out_lo = free & (xt < lo - tol_x)
        out_hi = free & (xt > hi + tol_x)
        wrong = (fix_lo & (grad < -tol_g)) | (fix_hi & (grad > tol_g))
        # A verified row has nothing to change, so its active set and iterate stay put.
        done = ~(out_lo | out_hi | wrong).any(axis=1)
        if done.all():
            break
        fix_lo = (fix_lo & ~wrong) | out_lo
        fix_hi = (fix_hi & ~wrong) | out_hi
    if done.any():
        rows = todo[done]
        xd = np.minimum(np.maximum(xt[done], lo), hi)
        x[rows] = xd
        ok[rows] = True
        q = (Gt[done] @ xd[..., None])[..., 0]
        bound[rows] = cc + (xd * (q - 2.0 * bt[done])).sum(1)
    return x, bound, ok


@dataclass(frozen=True)
class _BoxPatterns:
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

    def take(self, sel: np.ndarray) -> "_BoxPatterns":
        """The patterns of the sequences ``sel`` only."""
        return _BoxPatterns(self.AD[sel], self.ce[sel], self.free)


def _box_patterns(G: np.ndarray, lo: float, hi: float, max_n: int = 4) -> _BoxPatterns | None:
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
    return _BoxPatterns(np.ascontiguousarray(AD), np.concatenate([c, e], axis=2), free)


def box_qp_patterns(bp: _BoxPatterns, G: np.ndarray, b: np.ndarray, cc: float, lo: float,
                    hi: float):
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


def _reduced_inverses(G: np.ndarray, max_n: int = 6) -> np.ndarray | None:
    """For every free set (bit mask), the inverse of G with fixed rows and columns replaced by
    the identity: the active-set step of :func:`box_qp` becomes one product.  Only for
    ``n <= max_n`` (2^n masks per sequence)."""
    S, n, _ = G.shape
    if n > max_n:
        return None
    masks = np.arange(1 << n)
    free = (masks[:, None] >> np.arange(n)) & 1 == 1  # (2^n, n)
    both = free[:, :, None] & free[:, None, :]
    K = np.where(both[None], G[:, None], np.eye(n))  # (S, 2^n, n, n)
    return np.linalg.inv(K)


@dataclass(frozen=True)
class _Family:
    """Everything about a set of mode sequences that depends only on j0 mod L."""

    offsets: np.ndarray
    M: np.ndarray
    Mt: np.ndarray
    G: np.ndarray
    Ginv: np.ndarray
    Kinv: np.ndarray | None  # (S, 2^n, n, n) reduced-system inverses, for small n
    th_lo: np.ndarray  # (S, N-1) region bounds of the heading rows, relative to theta_j0
    th_hi: np.ndarray
    patterns: _BoxPatterns | None  # every box active set, for small n
    dirs: np.ndarray  # (S, N, N, 2): h T[k, i] (cos, sin) of mode i, for the safety rows


@dataclass
class SequenceResult:
    """Outcome of one enumeration solve (internal: ``HybridMPC`` turns it into a Solution)."""

    feasible: bool
    cost: float
    omega: np.ndarray | None
    sequence: tuple[int, ...] | None
    sequences: int = 0
    qps: int = 0
    unconstrained_hits: int = 0
    certified_infeasible: int = 0
    pruned: int = 0
    qp_iterations: int = 0
    extra: dict = field(default_factory=dict)


class EnumerationSolver:
    """Mode-sequence enumeration on ProxSuite (see module docstring).

    Parameters
    ----------
    params : MPCParams
    exhaustive : bool
        Brute force: every sequence of paper modes (L^(N-1)), each solved as a QP from a cold
        start, no pruning or shortcut of any kind.  For testing only.
    """

    def __init__(self, params, *, exhaustive: bool = False) -> None:
        self.params = params
        self.exhaustive = exhaustive
        N = params.horizon
        self._n = 2 * N
        self._n_in = 2 * N - 1
        if exhaustive:
            half = params.modes // 2
            steps = range(-half, params.modes - half)
            self._offsets = np.array(
                [np.concatenate([[0], np.cumsum(d)]) for d in itertools.product(steps, repeat=N - 1)],
                dtype=int,
            ).reshape(-1, N)
        else:
            self._offsets = relative_sequences(N, params.max_mode_jump)
        self._h = 0.5 * params.r * params.Ts
        self._k_th = params.r / params.l * params.Ts
        self._lower = np.tril(np.ones((N, N)))
        # Sequence-independent rows of M: heading and input-change rows.
        sq = np.sqrt(np.asarray(params.Q, dtype=float))
        sr = np.sqrt(np.asarray(params.R, dtype=float))
        self._sq = sq
        tmpl = np.zeros((5 * N, 2 * N))
        for k in range(N):
            for i in range(k + 1):
                tmpl[5 * k + 2, 2 * i] = -sq[2] * self._k_th
                tmpl[5 * k + 2, 2 * i + 1] = sq[2] * self._k_th
            tmpl[5 * k + 3, 2 * k] = sr[0]
            tmpl[5 * k + 4, 2 * k + 1] = sr[1]
            if k > 0:
                tmpl[5 * k + 3, 2 * k - 2] = -sr[0]
                tmpl[5 * k + 4, 2 * k - 1] = -sr[1]
        self._template = tmpl
        # Heading rows theta(k) - theta(0) for k = 1..N-1, unit-normalised.
        th_rows = np.zeros((N - 1, 2 * N))
        for k in range(1, N):
            th_rows[k - 1, 0 : 2 * k : 2] = -self._k_th
            th_rows[k - 1, 1 : 2 * k : 2] = self._k_th
        self._th_norm = np.linalg.norm(th_rows, axis=1)
        self._th_rows = th_rows / self._th_norm[:, None] if N > 1 else th_rows
        self._lo = np.full(self._n, params.omega_min, dtype=float)
        self._hi = np.full(self._n, params.omega_max, dtype=float)
        self._dth_min = self._k_th * (params.omega_min - params.omega_max)
        self._dth_max = self._k_th * (params.omega_max - params.omega_min)
        self._workspaces: dict[tuple[int, ...], _QP] = {}
        self._families: dict[int, _Family] = {}
        self._phi_lo, self._phi_hi = self._start_intervals(self._offsets)

    # ------------------------------------------------------------------ sequences
    def _family(self, j0: int) -> _Family:
        """Sequence data that depends only on j0 mod L: angles, M, M'M and its inverse."""
        key = j0 % self.params.modes
        fam = self._families.get(key)
        if fam is None:
            N = self.params.horizon
            ang = mode_angle(key + self._offsets, self.params.modes)
            cos_a, sin_a = np.cos(ang), np.sin(ang)
            T = self._lower[None]
            X = (self._sq[0] * self._h) * T * cos_a[:, None, :]
            Y = (self._sq[1] * self._h) * T * sin_a[:, None, :]
            M = np.empty((len(ang), 5 * N, 2 * N))
            M[:] = self._template
            M[:, 0::5, 0::2] = X
            M[:, 0::5, 1::2] = X
            M[:, 1::5, 0::2] = Y
            M[:, 1::5, 1::2] = Y
            Mt = np.ascontiguousarray(M.transpose(0, 2, 1))
            G = Mt @ M
            width = 2 * math.pi / self.params.modes
            th_lo = (self._offsets[:, 1:] - 0.5) * width / self._th_norm
            th_hi = (self._offsets[:, 1:] + 0.5) * width / self._th_norm
            fam = _Family(self._offsets, M, Mt, G, np.linalg.inv(G),
                          _reduced_inverses(G), th_lo, th_hi,
                          _box_patterns(G, self.params.omega_min, self.params.omega_max),
                          self._h * T[..., None] * np.stack([cos_a, sin_a], axis=-1)[:, None, :, :])
            self._families[key] = fam
        return fam

    def _reachable(self, offs: np.ndarray, phi: float) -> np.ndarray:
        """Which sequences have headings that the wheel box can keep in their regions.

        ``phi`` is theta(t) minus the centre of its mode.  The heading is a 1-D integrator with
        an independently boxed increment per step, so the headings from which a sequence can be
        followed form an interval, computed once by propagating backwards from its last region
        (``self._phi_lo``, ``self._phi_hi``); only the comparison is left per step.
        """
        return (phi >= self._phi_lo) & (phi <= self._phi_hi)

    def _start_intervals(self, offs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.exhaustive or offs.shape[1] == 1:
            return np.full(len(offs), -np.inf), np.full(len(offs), np.inf)
        width = 2 * math.pi / self.params.modes
        half = 0.5 * width
        lo = offs[:, -1] * width - half
        hi = offs[:, -1] * width + half
        for k in range(offs.shape[1] - 2, -1, -1):
            centre = offs[:, k] * width
            empty = lo > hi
            lo = np.maximum(centre - half, lo - self._dth_max)
            hi = np.minimum(centre + half, hi - self._dth_min)
            lo[empty] = np.inf  # an empty interval stays empty
        return lo, hi

    # ------------------------------------------------------------------ solve
    def solve(self, data: TrackingData, previous: tuple[int, ...] | None = None) -> SequenceResult:
        """Optimum over all mode sequences for one step.

        Parameters
        ----------
        data : TrackingData
        previous : tuple of int, optional
            The previous step's optimal extended sequence; its shift is tried first.
        """
        p = self.params
        N = p.horizon
        L = p.modes
        fam = self._family(data.j0)
        phi = float(data.q0[2]) - mode_angle(data.j0, L)
        keep = self._reachable(fam.offsets, phi)
        keep_all = bool(keep.all())
        if keep_all:
            offs, M, Mt, G, Ginv, Kinv = fam.offsets, fam.M, fam.Mt, fam.G, fam.Ginv, fam.Kinv
        else:
            sel = np.flatnonzero(keep)
            offs = fam.offsets[sel]
            M, Mt, G, Ginv = fam.M[sel], fam.Mt[sel], fam.G[sel], fam.Ginv[sel]
            Kinv = fam.Kinv[sel] if fam.Kinv is not None else None
        S = len(offs)
        res = SequenceResult(False, math.inf, None, None, sequences=S)
        if S == 0:
            return res
        c = data.c
        b = Mt @ c
        e = data.e
        # Safety rows (Eq. 13): e_k . sum_{i<=k} h (wL_i + wR_i) d_i, unit-normalised.
        P = ((fam.dirs if keep_all else fam.dirs[sel]) @ e[:, :, None])[..., 0]
        norms = np.maximum(np.sqrt(2.0 * (P * P).sum(axis=2)), 1e-300)
        P /= norms[:, :, None]
        rhs_n = data.safety_rhs[None, :] / norms
        shift = phi / self._th_norm
        th_lo = (fam.th_lo if keep_all else fam.th_lo[sel]) - shift
        th_hi = (fam.th_hi if keep_all else fam.th_hi[sel]) - shift
        tol = p.feas_tol
        cc = float(c @ c)

        best_cost, best_s, best_w = math.inf, -1, None
        if self.exhaustive:
            lb = np.full(S, -math.inf)
            order = range(S)
        else:
            if fam.patterns is not None:
                bp = fam.patterns if keep_all else fam.patterns.take(sel)
                w, lb, boxed = box_qp_patterns(bp, G, b, cc, p.omega_min, p.omega_max)
            else:
                w, lb, boxed = box_qp(G, b, cc, p.omega_min, p.omega_max, Ginv=Ginv, Kinv=Kinv,
                                      max_iter=_BOX_ITER)
            # A box-QP optimum that meets every other constraint is that sequence's optimum.
            exact = boxed & ((P @ (w[:, 0::2] + w[:, 1::2])[..., None])[..., 0] <= rhs_n + tol).all(axis=1)
            if N > 1:
                th = w @ self._th_rows.T
                exact &= ((th >= th_lo - tol) & (th <= th_hi + tol)).all(axis=1)
            hits = np.flatnonzero(exact)
            res.unconstrained_hits = len(hits)
            if len(hits):
                best_s = int(hits[np.argmin(lb[hits])])
                best_cost, best_w = float(lb[best_s]), w[best_s]
            # Only sequences whose bound can still beat the incumbent need any more work.
            bar = best_cost - 1e-12 * max(1.0, abs(best_cost)) if len(hits) else math.inf
            open_ = ~exact & (lb < bar)
            res.pruned = S - len(hits) - int(np.count_nonzero(open_))
            order = []
            if open_.any():
                # Box-only certificate of infeasibility for the safety rows.
                reach = 2.0 * np.minimum(P * p.omega_min, P * p.omega_max).sum(axis=2)
                cert = open_ & np.any(reach > rhs_n + tol, axis=1)
                res.certified_infeasible = int(np.count_nonzero(cert))
                rest = np.flatnonzero(open_ & ~cert)
                order = rest[np.argsort(lb[rest], kind="stable")].tolist()
                if previous is not None and len(order) > 1:
                    shifted = np.array(tuple(previous[1:]) + (previous[-1],)) - data.j0
                    hit = np.flatnonzero(np.all(offs == shifted, axis=1))
                    if hit.size and int(hit[0]) in order:
                        order.remove(int(hit[0]))
                        order.insert(0, int(hit[0]))
        for s in order:
            if lb[s] >= best_cost - 1e-12 * max(1.0, abs(best_cost)):
                res.pruned += 1
                continue
            # This sequence's rows: heading (theta(k) in its region, k >= 1), then safety.
            C = np.vstack([self._th_rows, np.repeat(P[s], 2, axis=1)])
            lo = np.concatenate([th_lo[s], np.full(N, -_INF)])
            hi = np.concatenate([th_hi[s], rhs_n[s]])
            x, cost, iters = self._qp(offs[s], G[s], b[s], cc, C, lo, hi)
            res.qps += 1
            res.qp_iterations += iters
            if x is not None and cost < best_cost:
                best_cost, best_s, best_w = cost, s, x
        if best_s < 0:
            return res
        r = M[best_s] @ best_w - c
        res.feasible = True
        res.cost = float(r @ r)
        res.omega = best_w.reshape(N, 2)
        res.sequence = tuple((data.j0 + offs[best_s]).tolist())
        return res

    # ------------------------------------------------------------------ one QP
    def _new_qp(self, max_iter: int) -> _QP:
        qp = _QP(self._n, 0, self._n_in, True)
        st = qp.settings
        st.eps_abs = self.params.qp_eps_abs
        st.eps_rel = 0.0
        st.max_iter = max_iter
        st.verbose = False
        return qp

    def _qp(self, seq, G, b, cc, C, lo, hi):
        """Solve one sequence's QP; returns (w or None, cost, iterations).

        The cost is scaled so the Hessian's largest diagonal entry is 2 (B's entries are near
        1e-3, so the raw Hessian is near 1e-6 and tolerances would be meaningless); the rows of
        C are already unit vectors, so the residuals are in metres and radians.
        """
        scale = 1.0 / max(float(G.diagonal().max()), 1e-300)
        H = (2.0 * scale) * G
        g = (-2.0 * scale) * b
        key = tuple(seq.tolist())
        qp = None if self.exhaustive else self._workspaces.get(key)
        if qp is not None:
            qp.update(H=H, g=g, C=C, l=lo, u=hi, update_preconditioner=True)
            qp.settings.initial_guess = _WARM
        else:
            qp = self._new_qp(_QUICK_ITER)
            qp.init(H, g, None, None, C, lo, hi, self._lo, self._hi)
            if not self.exhaustive:
                self._workspaces[key] = qp
        qp.solve()
        info = qp.results.info
        iters = int(info.iter)
        if info.status != _SOLVED:
            # A ProxSuite workspace that stopped at max_iter does not recover on a re-solve:
            # drop it, and settle the question on fresh ones.
            self._workspaces.pop(key, None)
            if not self._phase1_feasible(C, lo, hi):
                return None, math.inf, iters
            qp = self._new_qp(self.params.qp_max_iter)
            qp.settings.eps_primal_inf = 1e-30  # feasibility is settled
            qp.init(H, g, None, None, C, lo, hi, self._lo, self._hi)
            qp.solve()
            info = qp.results.info
            iters += int(info.iter)
            if info.status != _SOLVED:
                return None, math.inf, iters
        x = self._polish(np.clip(qp.results.x, self._lo, self._hi), qp.results.z, G, b, C, lo, hi)
        cost = cc - 2.0 * float(b @ x) + float(x @ G @ x)
        return x, cost, iters

    def _polish(self, x, z, G, b, C, lo, hi):
        """Refine a ProxSuite solution on its active set by one KKT solve.

        The Hessian is flat along some directions (entries near 1e-6 next to 1e-4), so a
        tolerance on the residuals leaves wheel speeds off by up to 1e-4 rad/s and the cost by
        1e-6.  The active constraints, read off the duals and the slacks, are enforced as
        equalities and the KKT system solved directly; the result is kept only if it is
        feasible and no worse.
        """
        n = self._n
        A_all = np.vstack([C, np.eye(n)])
        lo_all = np.concatenate([lo, self._lo])
        hi_all = np.concatenate([hi, self._hi])
        ax = A_all @ x
        at_lo = ((ax - lo_all) < 1e-7) | (z < -1e-9)
        at_hi = ((hi_all - ax) < 1e-7) | (z > 1e-9)
        act = at_lo | at_hi
        A = A_all[act]
        target = np.where(at_hi, hi_all, lo_all)[act]
        m = len(A)
        K = np.zeros((n + m, n + m))
        K[:n, :n] = G
        K[:n, n:] = A.T
        K[n:, :n] = A
        sol = np.linalg.lstsq(K, np.concatenate([b, target]), rcond=None)[0]
        cand = np.clip(sol[:n], self._lo, self._hi)
        ac = A_all @ cand
        tol = self.params.feas_tol
        if np.all(ac <= hi_all + tol) and np.all(ac >= lo_all - tol):
            if cand @ G @ cand - 2 * b @ cand <= x @ G @ x - 2 * b @ x:
                return cand
        return x

    def _phase1_feasible(self, C, lo, hi) -> bool:
        """Whether ``lo <= C w <= hi`` has a solution in the wheel box.

        Solves min t + 1e-6/2 |(w, t)|^2 s.t. C w - t <= hi, C w + t >= lo, t >= 0: always
        feasible and well conditioned, so ProxSuite converges fast; the linear term makes t
        exactly 0 when the constraints can be met (the small uniform regularisation cannot pay
        for a violation).  The verdict is read off the returned point's true violation.
        """
        n = self._n
        fin_hi = hi < _INF / 2
        fin_lo = lo > -_INF / 2
        A = np.vstack([
            np.hstack([C[fin_hi], -np.ones((int(fin_hi.sum()), 1))]),
            np.hstack([-C[fin_lo], -np.ones((int(fin_lo.sum()), 1))]),
        ])
        ub = np.concatenate([hi[fin_hi], -lo[fin_lo]])
        H = np.eye(n + 1) * 1e-6
        gvec = np.zeros(n + 1)
        gvec[n] = 1.0
        qp = _QP(n + 1, 0, len(A), True)
        qp.settings.eps_abs = 1e-10
        qp.settings.eps_rel = 0.0
        qp.settings.max_iter = 200
        # Phase 1 is feasible by construction: switch ProxSuite's infeasibility test off, as
        # it misfires on these rows (SPEC.md: a feasible QP reported PRIMAL_INFEASIBLE).
        qp.settings.eps_primal_inf = 1e-30
        qp.settings.eps_dual_inf = 1e-30
        qp.settings.verbose = False
        qp.init(H, gvec, None, None, A, np.full(len(A), -_INF), ub,
                np.append(self._lo, 0.0), np.append(self._hi, _INF))
        qp.solve()
        w = np.clip(qp.results.x[:n], self._lo, self._hi)
        cw = C @ w
        viol = max(float(np.max(cw - hi)), float(np.max(lo - cw)), 0.0)
        return viol <= _PHASE1_TOL
