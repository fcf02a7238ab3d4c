"""Exact hybrid MPC by mode-sequence enumeration: one small dense QP per sequence on ProxSuite.

For a fixed sequence of (extended) modes the PWA prediction is linear in the wheel speeds, so
each sequence is a convex QP; the minimum over all sequences is the MIQP's optimum.  Speed comes
from doing as little as possible, exactly:

1. *Reachability*: the heading is a 1-D integrator whose increment is boxed independently per
   step, so the set of headings a sequence can reach under its own region constraints is an
   interval computed exactly; only sequences with a non-empty interval at every step are kept.
2. *Box bounds*: every reachable sequence's minimum over the wheel box, by a primal active-set
   method (:func:`kernels.box_min`).  Each is a lower bound on its QP, and where its minimiser
   meets every other constraint it *is* the QP's optimum, with no QP solved.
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

The per-sequence loops (steps 1-3, 5, 6) are compiled, in :mod:`platoon.solvers.kernels`; the
per-sequence QP lives in :mod:`platoon.solvers.sequence_qp`; this module holds the family cache
and the search.
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from platoon.problem.model import mode_angle
from platoon.problem.tracking import TrackingData
from platoon.solvers.dense import gram, residual_sq
from platoon.solvers.dense import warm_up as warm_up_dense
from platoon.solvers.kernels import (
    CERTIFIED,
    EXACT,
    PRUNED,
    UNREACHABLE,
    farkas_dead,
    lagrangian_bounds,
    screen,
    sequence_rows,
    warm_up,
    work_arrays,
)
from platoon.solvers.result import SequenceResult
from platoon.solvers.sequence_qp import INF, SequenceQP

__all__ = ["EnumerationSolver", "relative_sequences"]


def relative_sequences(horizon: int, jump: int) -> np.ndarray:
    """All mode offsets ``(j1 - j0, ..., j_{N-1} - j0)`` with steps in ``[-jump, jump]``.

    Returns an int array (S, N) whose first column is 0.
    """
    steps = range(-jump, jump + 1)
    rows = [np.concatenate([[0], np.cumsum(d)]) for d in itertools.product(steps, repeat=horizon - 1)]
    return np.array(rows, dtype=int).reshape(-1, horizon)


@dataclass(frozen=True)
class _Family:
    """Everything about the mode sequences that depends only on j0 mod L (contiguous arrays)."""

    offsets: np.ndarray
    M: np.ndarray  # (S, 5N, 2N) least-squares matrices
    Mt: np.ndarray
    G: np.ndarray  # M'M
    th_lo: np.ndarray  # (S, N-1) region bounds of the heading rows, relative to theta_j0
    th_hi: np.ndarray
    dirs: np.ndarray  # (S, N, N, 2): h T[k, i] (cos, sin) of mode i, for the safety rows


class _Step(NamedTuple):
    """One step's QP data for every sequence of the family (:func:`kernels.screen`'s outputs).

    The arrays are the solver's work arrays, overwritten by the next step.

    Sequence ``s`` solves ``min cc - 2 b_s'w + w'G_s w`` over the wheel box subject to the
    heading rows ``th_lo_s <= theta_rows w <= th_hi_s`` and the unit-normalised safety rows
    ``P_s (wL + wR) <= rhs_n_s``.  ``status`` says what the screen made of it, ``lb`` is a lower
    bound on its QP (its optimum where ``status`` is EXACT), ``w`` its box minimiser.
    """

    family: _Family
    cc: float
    b: np.ndarray
    P: np.ndarray
    rhs_n: np.ndarray
    th_lo: np.ndarray
    th_hi: np.ndarray
    w: np.ndarray
    lb: np.ndarray
    status: np.ndarray
    order: np.ndarray  # the open sequences, best bound first (the previous step's shift first)
    best: int  # the best sequence whose box minimiser meets every row, or -1

    @property
    def offs(self) -> np.ndarray:
        """Mode offsets of every sequence of the family."""
        return self.family.offsets

    @property
    def G(self) -> np.ndarray:
        """Hessians of every sequence of the family."""
        return self.family.G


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
        self._h, self._k_th = params.step_gains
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
        self._th_norm = np.sqrt((th_rows**2).sum(axis=1))
        self._th_rows = th_rows / self._th_norm[:, None] if N > 1 else th_rows
        self._dth_min = self._k_th * (params.omega_min - params.omega_max)
        self._dth_max = self._k_th * (params.omega_max - params.omega_min)
        self._qps = SequenceQP(params, exhaustive=exhaustive)
        self._families: dict[int, _Family] = {}
        self._phi_lo, self._phi_hi = self._start_intervals(self._offsets)
        self._index = {tuple(row): i for i, row in enumerate(self._offsets.tolist())}
        # screen()'s output arrays per family, overwritten every step (see _Step).
        self._outputs: dict[tuple[int, int], tuple[np.ndarray, ...]] = {}  # (mode, rows)
        warm_up()
        warm_up_dense()

    # ------------------------------------------------------------------ sequences
    def _family(self, j0: int) -> _Family:
        """Sequence data that depends only on j0 mod L: angles, M and M'M."""
        key = j0 % self.params.modes
        fam = self._families.get(key)
        if fam is None:
            N = self.params.horizon
            ang = np.asarray(mode_angle(key + self._offsets, self.params.modes))
            # Scalar libm, not numpy's vectorised cos/sin (their AVX-512 paths round otherwise).
            cos_a = np.array([math.cos(a) for a in ang.ravel().tolist()]).reshape(ang.shape)
            sin_a = np.array([math.sin(a) for a in ang.ravel().tolist()]).reshape(ang.shape)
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
            G = np.empty((len(ang), 2 * N, 2 * N))
            gram(M, G)  # fixed order, not BLAS: the same bits on every CPU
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
                np.ascontiguousarray(th_lo),
                np.ascontiguousarray(th_hi),
                np.ascontiguousarray(
                    self._h * T[..., None] * np.stack([cos_a, sin_a], axis=-1)[:, None, :, :]
                ),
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

    def _prepare(self, data: TrackingData, previous: tuple[int, ...] | None = None) -> _Step:
        """One step's data, box bounds and screening for every sequence (see :class:`_Step`)."""
        p = self.params
        fam = self._family(data.j0)
        phi = float(data.q0[2]) - float(mode_angle(data.j0, p.modes))
        prev = -1
        if previous is not None and not self.exhaustive:
            j0 = data.j0
            shifted = tuple([j - j0 for j in previous[1:]] + [previous[-1] - j0])
            prev = self._index.get(shifted, -1)
        R = len(data.rows_rhs)
        out = self._outputs.get((data.j0 % p.modes, R))
        if out is None:
            out = self._outputs[(data.j0 % p.modes, R)] = work_arrays(len(fam.offsets), p.horizon, R)
        best, m, cc = screen(
            fam.G,
            fam.Mt,
            fam.dirs,
            fam.th_lo,
            fam.th_hi,
            self._phi_lo,
            self._phi_hi,
            self._th_rows,
            self._th_norm,
            data.c,
            data.rows_e,
            data.rows_rhs,
            data.rows_step,
            phi,
            p.omega_min,
            p.omega_max,
            p.feas_tol,
            prev,
            out,
        )
        b, P, rhs_n, th_lo, th_hi, w, lb, status, order = out
        return _Step(fam, cc, b, P, rhs_n, th_lo, th_hi, w, lb, status, order[:m], best)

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
        deadline : float, optional
            ``time.perf_counter()`` [s] after which no further QP is started.
        """
        p = self.params
        N = p.horizon
        st = self._prepare(data, previous)
        fam, G, b, lb = st.family, st.G, st.b, st.lb
        counts = np.bincount(st.status, minlength=5)
        S = len(st.status) - int(counts[UNREACHABLE])
        res = SequenceResult(False, math.inf, None, None, sequences=S)
        if S == 0:
            return res
        cc = st.cc
        best_cost, best_s, best_w = math.inf, -1, None
        if self.exhaustive:
            lb = np.full(len(lb), -math.inf)
            queue = np.flatnonzero(st.status != UNREACHABLE)
        else:
            res.unconstrained_hits = int(counts[EXACT])
            res.pruned = int(counts[PRUNED])
            res.certified_infeasible = int(counts[CERTIFIED])
            if st.best >= 0:
                # A copy: the work arrays are the next step's, and the answer outlives this one.
                best_s, best_cost, best_w = st.best, float(lb[st.best]), st.w[st.best].copy()
            queue = st.order
        qp_time = 0.0  # the longest QP of this solve [s], to judge whether another fits
        self._qps.begin_step()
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
            C, lo, hi = self._rows(s, st)
            x, cost, iters = self._qps.solve(fam.offsets[s], G[s], b[s], cc, C, lo, hi, deadline)
            qp_time = max(qp_time, time.perf_counter() - started)
            res.qps += 1
            res.qp_iterations += iters
            if self._qps.timed_out:
                res.optimal = False  # this sequence is left unsettled: the best so far
                break
            if x is not None and cost < best_cost:
                best_cost, best_s, best_w = cost, s, x
            if not self.exhaustive and queue.size:
                queue = self._narrow(queue, st, res, best_cost)
        if best_s < 0 or best_w is None:
            return res
        res.feasible = True
        res.cost = residual_sq(fam.M[best_s], best_w, data.c)
        res.omega = best_w.reshape(N, 2)
        res.sequence = tuple([data.j0 + j for j in fam.offsets[best_s].tolist()])
        return res

    def _narrow(self, queue: np.ndarray, st: _Step, res: SequenceResult, best_cost: float) -> np.ndarray:
        """What is left to solve after a QP, by what that QP taught: fewer, best bound first.

        A Farkas certificate (the QP was infeasible) is tried on every sequence left; the QP's
        multipliers give each one left a Lagrangian bound, and those that cannot beat
        ``best_cost`` go.  Counts what it certifies and prunes into ``res``.
        """
        p = self.params
        farkas = self._qps.last_farkas
        if farkas is not None:
            # The weights that made this sequence infeasible, tried on every one left: rows
            # shared (the same modes so far) fail alike, and similar ones often do.
            dead = self._farkas_certified(farkas, queue, st)
            res.certified_infeasible += int(np.count_nonzero(dead))
            queue = queue[~dead]
        nu = self._qps.last_duals
        if nu is None or queue.size == 0:
            return queue
        # This QP's multipliers give every sequence left a Lagrangian bound (valid for any
        # multipliers): sequences alike bind alike, so it is often close to their optimum.
        lb = st.lb
        lagrangian_bounds(
            nu, queue, st.G, st.b, st.cc, st.P, st.rhs_n, st.th_lo, st.th_hi, self._th_rows,
            p.omega_min, p.omega_max, lb,
        )  # fmt: skip
        bar = best_cost - 1e-12 * max(1.0, abs(best_cost))
        alive = lb[queue] < bar
        res.pruned += int(queue.size - np.count_nonzero(alive))
        queue = queue[alive]
        return queue[np.argsort(lb[queue], kind="stable")]

    def _rows(self, s: int, st: _Step) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Sequence ``s``'s constraint rows ``lo <= C w <= hi`` at step ``st``."""
        return sequence_rows(self._th_rows, st.P[s], st.rhs_n[s], st.th_lo[s], st.th_hi[s], INF)

    def _farkas_certified(self, y: np.ndarray, idx: np.ndarray, st: _Step) -> np.ndarray:
        """Which sequences ``idx`` the row weights ``y`` (N-1+R,) prove infeasible (kernels.farkas_dead)."""
        p = self.params
        return farkas_dead(
            y, idx, st.P, st.rhs_n, st.th_lo, st.th_hi, self._th_rows, p.omega_min, p.omega_max, p.feas_tol
        )

    def _dual_bounds(self, nu: np.ndarray, idx: np.ndarray, st: _Step) -> np.ndarray:
        """Lagrangian lower bounds of the sequences ``idx`` for row multipliers ``nu`` (N-1+R,)."""
        p = self.params
        lb = np.full(len(st.lb), -np.inf)
        lagrangian_bounds(
            nu,
            idx,
            st.G,
            st.b,
            st.cc,
            st.P,
            st.rhs_n,
            st.th_lo,
            st.th_hi,
            self._th_rows,
            p.omega_min,
            p.omega_max,
            lb,
        )
        return lb[idx]
