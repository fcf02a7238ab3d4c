"""Solver benchmark: exact enumeration (ProxSuite) against the paper's MIQP (CPLEX), side by side.

Cases are seeded random states: half in the paper's moving frame (x = y = theta = 0), half in a
world frame; leaders in every direction (ahead and behind) at 2-40 cm, so some are closer
than d_safe and infeasible; previous wheel speeds anywhere in the limits; leader predictions
held or moving.  Both backends solve the same cases in alternating chunks (the machine is noisy,
so only ratios in one run mean anything).  CPLEX's time is its ``solve()`` alone, the model built
beforehand; the enumeration's is the whole ``HybridMPC.solve`` call.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from platoon.control.mpc import HybridMPC, MPCParams
from platoon.control.tracking import tracking_data
from platoon.solvers.cases import random_cases

__all__ = ["random_cases", "BenchRow", "bench_horizon"]


@dataclass
class BenchRow:
    """Results for one horizon; times in milliseconds."""

    horizon: int
    cases: int
    infeasible: int
    enum_median_ms: float
    enum_p99_ms: float
    cplex_median_ms: float
    cplex_p99_ms: float
    qps_per_step: float
    sequences_per_step: float
    max_cost_diff: float
    feasibility_mismatches: int

    @property
    def ratio(self) -> float:
        """CPLEX median over enumeration median."""
        return self.cplex_median_ms / self.enum_median_ms


def bench_horizon(horizon: int, count: int = 300, seed: int = 0, progress=None, chunk: int = 25) -> BenchRow:
    """Benchmark one horizon on ``count`` seeded cases (``progress()`` called per case)."""
    from platoon.solvers.cplex import build_model  # optional dependency

    params = MPCParams(horizon=horizon)
    enum = HybridMPC(params)
    cases = random_cases(params, count, seed + 1000 * horizon)
    t_enum, t_cplex, qps, seqs = [], [], [], []
    worst, mismatches, infeasible = 0.0, 0, 0
    # Chunks of cases alternate between the two solvers: the machine drifts, so both see the
    # same conditions, and neither runs on caches the other has just thrashed.
    for start in range(0, count, chunk):
        block = cases[start : start + chunk]
        miqp = []
        for state, leader in block:
            model = build_model(params, tracking_data(params, state, leader))
            try:
                miqp.append(model.solve(params))
            finally:
                model.cpx.end()
        sols = []
        for state, leader in block:
            t0 = time.perf_counter()
            sols.append(enum.solve(state, leader))
            t_enum.append(time.perf_counter() - t0)
        for raw, sol in zip(miqp, sols):
            t_cplex.append(raw.extra["solve_time"])
            qps.append(sol.qps)
            seqs.append(sol.sequences)
            if sol.feasible != raw.feasible:
                mismatches += 1
            elif sol.feasible:
                worst = max(worst, abs(sol.cost - raw.cost) / max(1.0, abs(raw.cost)))
            infeasible += not sol.feasible
            if progress is not None:
                progress()
    ms = lambda a, q: float(np.percentile(np.asarray(a) * 1e3, q))  # noqa: E731
    return BenchRow(
        horizon=horizon,
        cases=count,
        infeasible=infeasible,
        enum_median_ms=ms(t_enum, 50),
        enum_p99_ms=ms(t_enum, 99),
        cplex_median_ms=ms(t_cplex, 50),
        cplex_p99_ms=ms(t_cplex, 99),
        qps_per_step=float(np.mean(qps)),
        sequences_per_step=float(np.mean(seqs)),
        max_cost_diff=worst,
        feasibility_mismatches=mismatches,
    )
