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
   incumbent.
5. *Bounds from every QP*: each QP solved hands its row multipliers to all sequences left; by
   weak duality the Lagrangian's minimum over the wheel box is a lower bound on each of their
   QPs, usually far tighter than the box bound when the safety rows bind (sequences alike bind
   alike).  Those bounds prune and re-order what is left.
6. *Certificates from every infeasible QP*: its phase-1 row weights are tried on every
   sequence left; where the weighted violation cannot be brought to zero anywhere in the box
   that sequence is infeasible, proved, with no QP.  Sequences sharing the failing prefix of
   modes share the rows, so one infeasible QP usually settles a whole subtree.
7. *Infeasible sequences*: a QP that has not converged after a few iterations is settled by a
   phase-1 QP (least worst-case violation), which ProxSuite solves fast either way.

The batched bounds live in :mod:`platoon.solvers.boxqp`, the per-sequence QP in
:mod:`platoon.solvers.sequence_qp`; this module holds the family cache and the search.
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from platoon.control.model import mode_angle
from platoon.control.tracking import TrackingData
from platoon.solvers.boxqp import BoxPatterns, box_patterns, box_qp, box_qp_patterns, reduced_inverses
from platoon.solvers.result import SequenceResult
from platoon.solvers.sequence_qp import INF, SequenceQP

__all__ = ["EnumerationSolver", "relative_sequences"]

#: Active-set iterations of the batched box QP where no pattern table is kept (large N).
_BOX_ITER = 6


def relative_sequences(horizon: int, jump: int) -> np.ndarray:
    """All mode offsets ``(j1 - j0, ..., j_{N-1} - j0)`` with steps in ``[-jump, jump]``.

    Returns an int array (S, N) whose first column is 0.
    """
    steps = range(-jump, jump + 1)
    rows = [np.concatenate([[0], np.cumsum(d)]) for d in itertools.product(steps, repeat=horizon - 1)]
    return np.array(rows, dtype=int).reshape(-1, horizon)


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
    patterns: BoxPatterns | None  # every box active set, for small n
    dirs: np.ndarray  # (S, N, N, 2): h T[k, i] (cos, sin) of mode i, for the safety rows


@dataclass(frozen=True)
class _Step:
    """One step's QP data for the S reachable sequences.

    Sequence ``s`` solves ``min cc - 2 b_s'w + w'G_s w`` over the wheel box subject to the
    heading rows ``th_lo_s <= theta_rows w <= th_hi_s`` and the unit-normalised safety rows
    ``P_s (wL + wR) <= rhs_n_s``.
    """

    family: _Family
    sel: np.ndarray  # indices into the family's sequences
    keep_all: bool
    offs: np.ndarray
    M: np.ndarray
    G: np.ndarray
    Ginv: np.ndarray
    Kinv: np.ndarray | None
    b: np.ndarray
    cc: float
    P: np.ndarray
    rhs_n: np.ndarray
    th_lo: np.ndarray
    th_hi: np.ndarray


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
        self._dth_min = self._k_th * (params.omega_min - params.omega_max)
        self._dth_max = self._k_th * (params.omega_max - params.omega_min)
        self._qps = SequenceQP(params, exhaustive=exhaustive)
        self._families: dict[int, _Family] = {}
        self._phi_lo, self._phi_hi = self._start_intervals(self._offsets)

    # ------------------------------------------------------------------ sequences
    def _family(self, j0: int) -> _Family:
        """Sequence data that depends only on j0 mod L: angles, M, M'M and its inverse."""
        key = j0 % self.params.modes
        fam = self._families.get(key)
        if fam is None:
            N = self.params.horizon
            ang = np.asarray(mode_angle(key + self._offsets, self.params.modes))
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
            # theta(k), k >= 1, strictly inside its half-open cell: cell_margin from each edge.
            m = self.params.cell_margin
            th_lo = ((self._offsets[:, 1:] - 0.5) * width + m) / self._th_norm
            th_hi = ((self._offsets[:, 1:] + 0.5) * width - m) / self._th_norm
            fam = _Family(
                self._offsets,
                M,
                Mt,
                G,
                np.linalg.inv(G),
                reduced_inverses(G),
                th_lo,
                th_hi,
                box_patterns(G, self.params.omega_min, self.params.omega_max),
                self._h * T[..., None] * np.stack([cos_a, sin_a], axis=-1)[:, None, :, :],
            )
            self._families[key] = fam
        return fam

    @property
    def sequences(self) -> np.ndarray:
        """Mode offsets (S, N) from the measured mode of every sequence searched, first column 0."""
        return self._offsets

    def reset(self) -> None:
        """Forget the warm-started QP workspaces (the family cache stays: it is pure data)."""
        self._qps.reset()

    def reachable(self, phi: float) -> np.ndarray:
        """Which sequences have headings that the wheel box can keep in their regions.

        Returns a bool per sequence of :attr:`sequences`.  ``phi`` [rad] is theta(t) minus the
        centre of its mode.  The heading is a 1-D integrator with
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
        inner = half - self.params.cell_margin  # k >= 1 keeps off the edges; theta(0) is measured
        lo = offs[:, -1] * width - inner
        hi = offs[:, -1] * width + inner
        for k in range(offs.shape[1] - 2, -1, -1):
            centre = offs[:, k] * width
            reach = inner if k >= 1 else half
            empty = lo > hi
            lo = np.maximum(centre - reach, lo - self._dth_max)
            hi = np.minimum(centre + reach, hi - self._dth_min)
            lo[empty] = np.inf  # an empty interval stays empty
        return lo, hi

    def _prepare(self, data: TrackingData) -> _Step:
        """One step's data for every reachable sequence (see :class:`_Step`)."""
        p = self.params
        fam = self._family(data.j0)
        phi = float(data.q0[2]) - float(mode_angle(data.j0, p.modes))
        keep = self.reachable(phi)
        keep_all = bool(keep.all())
        sel = np.flatnonzero(keep)
        if keep_all:
            offs, M, Mt, G, Ginv, Kinv = fam.offsets, fam.M, fam.Mt, fam.G, fam.Ginv, fam.Kinv
        else:
            offs = fam.offsets[sel]
            M, Mt, G, Ginv = fam.M[sel], fam.Mt[sel], fam.G[sel], fam.Ginv[sel]
            Kinv = fam.Kinv[sel] if fam.Kinv is not None else None
        c = data.c
        # Safety rows (Eq. 13): e_k . sum_{i<=k} h (wL_i + wR_i) d_i, unit-normalised.
        P = ((fam.dirs if keep_all else fam.dirs[sel]) @ data.e[:, :, None])[..., 0]
        norms = np.maximum(np.sqrt(2.0 * (P * P).sum(axis=2)), 1e-300)
        P /= norms[:, :, None]
        shift = phi / self._th_norm
        return _Step(
            family=fam,
            sel=sel,
            keep_all=keep_all,
            offs=offs,
            M=M,
            G=G,
            Ginv=Ginv,
            Kinv=Kinv,
            b=Mt @ c,
            cc=float(c @ c),
            P=P,
            rhs_n=data.safety_rhs[None, :] / norms,
            th_lo=(fam.th_lo if keep_all else fam.th_lo[sel]) - shift,
            th_hi=(fam.th_hi if keep_all else fam.th_hi[sel]) - shift,
        )

    # ------------------------------------------------------------------ solve
    def solve(
        self, data: TrackingData, previous: tuple[int, ...] | None = None, deadline: float | None = None
    ) -> SequenceResult:
        """Optimum over all mode sequences for one step.

        Parameters
        ----------
        data : TrackingData
        previous : tuple of int, optional
            The previous step's optimal extended sequence; its shift is tried first.
        """
        p = self.params
        N = p.horizon
        st = self._prepare(data)
        fam, sel, keep_all = st.family, st.sel, st.keep_all
        offs, M, G, Ginv, Kinv = st.offs, st.M, st.G, st.Ginv, st.Kinv
        b, c, P, rhs_n, th_lo, th_hi = st.b, data.c, st.P, st.rhs_n, st.th_lo, st.th_hi
        S = len(offs)
        res = SequenceResult(False, math.inf, None, None, sequences=S)
        if S == 0:
            return res
        tol = p.feas_tol
        cc = st.cc

        best_cost, best_s, best_w = math.inf, -1, None
        if self.exhaustive:
            lb = np.full(S, -math.inf)
            order: Sequence[int] = range(S)
        else:
            if fam.patterns is not None:
                bp = fam.patterns if keep_all else fam.patterns.take(sel)
                w, lb, boxed = box_qp_patterns(bp, G, b, cc, p.omega_min, p.omega_max)
            else:
                w, lb, boxed = box_qp(
                    G, b, cc, p.omega_min, p.omega_max, Ginv=Ginv, Kinv=Kinv, max_iter=_BOX_ITER
                )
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
            todo: list[int] = []
            if open_.any():
                # Box-only certificate of infeasibility for the safety rows.
                reach = 2.0 * np.minimum(P * p.omega_min, P * p.omega_max).sum(axis=2)
                cert = open_ & np.any(reach > rhs_n + tol, axis=1)
                res.certified_infeasible = int(np.count_nonzero(cert))
                rest = np.flatnonzero(open_ & ~cert)
                todo = rest[np.argsort(lb[rest], kind="stable")].tolist()
                if previous is not None and len(todo) > 1:
                    shifted = np.array(tuple(previous[1:]) + (previous[-1],)) - data.j0
                    hit = np.flatnonzero(np.all(offs == shifted, axis=1))
                    if hit.size and int(hit[0]) in todo:
                        todo.remove(int(hit[0]))
                        todo.insert(0, int(hit[0]))
            order = todo
        qp_time = 0.0  # the longest QP of this solve [s], to judge whether another fits
        queue = np.asarray(order, dtype=int)
        while queue.size:
            s = int(queue[0])
            queue = queue[1:]
            if lb[s] >= best_cost - 1e-12 * max(1.0, abs(best_cost)):
                res.pruned += 1
                continue
            if deadline is not None and time.perf_counter() + qp_time >= deadline:
                # No time for another QP (as long as the longest so far): the best so far.
                res.optimal = False
                break
            started = time.perf_counter()
            # This sequence's rows: heading (theta(k) in its region, k >= 1), then safety.
            C = np.vstack([self._th_rows, np.repeat(P[s], 2, axis=1)])
            lo = np.concatenate([th_lo[s], np.full(N, -INF)])
            hi = np.concatenate([th_hi[s], rhs_n[s]])
            x, cost, iters = self._qps.solve(offs[s], G[s], b[s], cc, C, lo, hi)
            qp_time = max(qp_time, time.perf_counter() - started)
            res.qps += 1
            res.qp_iterations += iters
            if x is not None and cost < best_cost:
                best_cost, best_s, best_w = cost, s, x
            nu = self._qps.last_duals
            if self.exhaustive or queue.size == 0:
                continue
            farkas = self._qps.last_farkas
            if farkas is not None:
                # The weights that made this sequence infeasible, tried on every one left: rows
                # shared (the same modes so far) fail alike, and similar ones often do.
                dead = self._farkas_certified(farkas, queue, P, rhs_n, th_lo, th_hi)
                res.certified_infeasible += int(np.count_nonzero(dead))
                queue = queue[~dead]
            if nu is None or queue.size == 0:
                continue
            # This QP's multipliers give every sequence left a Lagrangian bound (valid for any
            # multipliers): sequences alike bind alike, so it is often close to their optimum.
            dual = self._dual_bounds(nu, queue, G, b, cc, P, rhs_n, th_lo, th_hi, Ginv, x)
            lb[queue] = np.maximum(lb[queue], np.where(np.isfinite(dual), dual, -np.inf))
            bar = best_cost - 1e-12 * max(1.0, abs(best_cost))
            alive = lb[queue] < bar
            res.pruned += int(queue.size - np.count_nonzero(alive))
            queue = queue[alive]
            queue = queue[np.argsort(lb[queue], kind="stable")]
        if best_s < 0 or best_w is None:
            return res
        r = M[best_s] @ best_w - c
        res.feasible = True
        res.cost = float(r @ r)
        res.omega = best_w.reshape(N, 2)
        res.sequence = tuple((data.j0 + offs[best_s]).tolist())
        return res

    def _rows(self, idx, P, rhs_n, th_lo, th_hi):
        """The constraint rows of sequences ``idx``: C (S, 2N-1, 2N), lower and upper bounds."""
        N = self.params.horizon
        S = len(idx)
        C = np.empty((S, 2 * N - 1, 2 * N))
        C[:, : N - 1] = self._th_rows
        C[:, N - 1 :] = np.repeat(P[idx], 2, axis=2)
        lo = np.concatenate([th_lo[idx], np.full((S, N), -INF)], axis=1)
        hi = np.concatenate([th_hi[idx], rhs_n[idx]], axis=1)
        return C, lo, hi

    def _farkas_certified(self, y, idx, P, rhs_n, th_lo, th_hi) -> np.ndarray:
        """Which sequences ``idx`` the row weights ``y`` prove infeasible.

        With ``v(w) = sum_{y>0} y (C w - hi) + sum_{y<0} |y| (lo - C w)``, a weighted sum of
        violations, ``min over the box of v > feas_tol * |y|_1`` means every wheel speed in the
        box breaks some row by more than the tolerance: a proof, whatever ``y`` (>= 0 per side).
        """
        p = self.params
        C, lo, hi = self._rows(idx, P, rhs_n, th_lo, th_hi)
        yp, yn = np.maximum(y, 0.0), np.maximum(-y, 0.0)
        yn[self.params.horizon - 1 :] = 0.0  # safety rows have no lower bound
        ys = yp - yn
        coef = (ys[None, None, :] @ C)[:, 0]
        low = np.minimum(coef * p.omega_min, coef * p.omega_max).sum(axis=1)
        value = low - hi @ yp + lo @ yn
        return value > p.feas_tol * float(np.abs(ys).sum())

    def _dual_bounds(self, nu, idx, G, b, cc, P, rhs_n, th_lo, th_hi, Ginv, x) -> np.ndarray:
        """Lagrangian lower bounds of the sequences ``idx`` for row multipliers ``nu`` (2N-1,).

        ``nu`` holds multipliers of the heading rows (signed: positive at the upper edge) and of
        the safety rows (>= 0).  For every sequence ``t`` the Lagrangian
        ``L_t(w) = J_t(w) + nu'(C_t w - bound)`` has a minimum over the wheel box at most
        ``t``'s QP optimum (weak duality, any multipliers).  Two lower bounds of that minimum,
        the better one kept: ``L_t``'s unconstrained minimum, and its linearisation at the
        point ``x`` (2N,) (any point of the box; convexity) minimised over the box, which is
        exact when ``x`` is the Lagrangian's minimiser.
        """
        p = self.params
        N = p.horizon
        nu_th = nu[: N - 1]
        nu_s = np.maximum(nu[N - 1 :], 0.0)
        shift = nu_th @ self._th_rows + np.repeat(np.einsum("k,ski->si", nu_s, P[idx]), 2, axis=1)
        bb = b[idx] - 0.5 * shift
        const = th_hi[idx] @ np.maximum(nu_th, 0.0) - th_lo[idx] @ np.maximum(-nu_th, 0.0) + rhs_n[idx] @ nu_s
        free_min = cc - np.einsum("si,si->s", bb, (Ginv[idx] @ bb[..., None])[..., 0])
        Gx = G[idx] @ x
        value = cc + (Gx - 2.0 * bb) @ x
        grad = 2.0 * (Gx - bb)
        step = np.minimum(grad * (p.omega_min - x), grad * (p.omega_max - x)).sum(axis=1)
        return np.maximum(free_min, value + step) - const

    # ------------------------------------------------------------------ one QP
