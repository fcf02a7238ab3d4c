"""Solver benchmark: exact enumeration (ProxSuite) against the paper's MIQP (CPLEX), side by side.

Cases are seeded random states: half in the paper's moving frame (x = y = theta = 0), half in a
world frame; leaders in every direction (ahead and behind) at 2-40 cm, so some are closer
than d_safe and infeasible; previous wheel speeds anywhere in the limits; leader predictions
held or moving.  Both backends solve the same cases in alternating chunks (the machine is noisy,
so only ratios in one run mean anything).  CPLEX's time is its ``solve()`` alone, the model built
beforehand; the enumeration's is the whole ``HybridMPC.solve`` call.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from platoon.control.mpc import HybridMPC, Solution
from platoon.problem.guards import guard_rows, reach
from platoon.problem.obstacles import Obstacle
from platoon.problem.params import MPCParams
from platoon.problem.tracking import tracking_data
from platoon.solvers.result import SequenceResult
from platoon.studies.cases import random_cases

__all__ = ["random_cases", "BenchRow", "bench_horizon", "with_obstacles"]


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
    #: DAQP's branch and bound: its solve call alone, and the problem's build with it
    daqp_median_ms: float
    daqp_p99_ms: float
    daqp_build_solve_median_ms: float
    qps_per_step: float
    sequences_per_step: float
    max_cost_diff: float
    feasibility_mismatches: int
    #: answers whose cost, re-simulated with the PWA model's own mode rule, differs from the
    #: reported one beyond the backend's tolerance (1e-9 relative for the enumeration, 1e-6 MIQP)
    dishonest: int = 0
    #: the same count per backend
    dishonest_by_backend: dict | None = None
    #: obstacles in reach of every case (each a row of Eq. 13's form per step; 0: the paper's)
    obstacles: int = 0

    @property
    def ratio(self) -> float:
        """CPLEX median over enumeration median."""
        return self.cplex_median_ms / self.enum_median_ms

    @property
    def daqp_ratio(self) -> float:
        """DAQP's solve-call median over the enumeration's whole-step median."""
        return self.daqp_median_ms / self.enum_median_ms


def with_obstacles(params: MPCParams, cases: list, count: int, seed: int) -> list:
    """``cases`` (state, leader) with ``count`` circular obstacles in reach of each: (state, leader, guards).

    Each obstacle (radius 2-6 cm) sits in a random direction where its tangent row is met at
    standstill but within the horizon's reach (up to ``reach`` away: it can bind); its rows
    are those ``mpc.avoid = "all"`` adds (:func:`platoon.problem.guards.guard_rows`, in the
    case's own frame).  (Rows broken at standstill: tests/solvers/test_guards.py; DAQP's branch
    and bound calls some of those infeasible at N = 1 where the other three solve them.)
    """
    rng = np.random.default_rng(seed)
    body, far = 0.035, reach(params)
    out = []
    for state, leader in cases:
        obs = []
        for _ in range(count):
            radius, a = rng.uniform(0.02, 0.06), rng.uniform(-math.pi, math.pi)
            d = rng.uniform(0.0, far) + radius + body + params.margin
            obs.append(Obstacle(state[0] + d * math.cos(a), state[1] + d * math.sin(a), radius=radius))
        guards = guard_rows(params, np.array([state[0], state[1], 0.0]), [], obs, body)
        out.append((state, leader, guards))
    return out


def _time_cplex(params: MPCParams, block: list, repeats: int) -> tuple[list, list[float]]:
    """CPLEX's answers to ``block`` and the median of ``repeats`` solve times each (a model each)."""
    from platoon.solvers.cplex import build_model  # optional dependency

    answers, medians = [], []
    for state, leader, guards in block:
        times = []
        for _ in range(repeats):
            model = build_model(params, tracking_data(params, state, leader, guards=guards))
            try:
                raw = model.solve(params)
            finally:
                model.cpx.end()
            times.append(raw.extra["solve_time"])
        answers.append(raw)
        medians.append(float(np.median(times)))
    return answers, medians


def _time_daqp(daqp, params: MPCParams, block: list, repeats: int) -> tuple[list, list[float], list[float]]:
    """DAQP's answers to ``block``, its solve times alone and with the build (medians of ``repeats``).

    The polish after it (ours, for exact answers) is left out of both.
    """
    answers, alone, with_build = [], [], []
    for state, leader, guards in block:
        times, solve = [], []
        for _ in range(repeats):
            t0 = time.perf_counter()
            dq = daqp.solve(tracking_data(params, state, leader, guards=guards))
            times.append(time.perf_counter() - t0 - dq.extra.get("polish_time", 0.0))
            solve.append(dq.extra["solve_time"])
        answers.append(dq)
        with_build.append(float(np.median(times)))
        alone.append(float(np.median(solve)))
    return answers, alone, with_build


def _time_enumeration(enum: HybridMPC, block: list, repeats: int) -> tuple[list, list[float]]:
    """The enumeration's answers to ``block`` and its step times (each repeat from a reset)."""
    answers, medians = [], []
    for state, leader, guards in block:
        times = []
        for _ in range(repeats):
            enum.reset()
            t0 = time.perf_counter()
            sol = enum.solve(state, leader, guards=guards)
            times.append(time.perf_counter() - t0)
        answers.append(sol)
        medians.append(float(np.median(times)))
    return answers, medians


@dataclass
class _Tally:
    """The three backends' answers compared case by case, and each re-simulated on its own."""

    params: MPCParams
    qps: list[int] = field(default_factory=list)
    seqs: list[int] = field(default_factory=list)
    worst: float = 0.0
    mismatches: int = 0
    infeasible: int = 0
    dishonest: dict[str, int] = field(default_factory=lambda: {"enumeration": 0, "cplex": 0, "daqp": 0})

    def compare(self, case: tuple, sol: Solution, raw: SequenceResult, dq: SequenceResult) -> None:
        """Feasibility and costs of one case: the enumeration (``sol``), CPLEX (``raw``), DAQP (``dq``)."""
        self.qps.append(sol.qps)
        self.seqs.append(sol.sequences)
        if not (sol.feasible == raw.feasible == dq.feasible):
            self.mismatches += 1
        elif sol.feasible:
            costs = (sol.cost, raw.cost, dq.cost)
            best = min(costs)
            self.worst = max(self.worst, *(abs(c - best) / max(1.0, abs(best)) for c in costs))
        self._honest("enumeration", case, sol.feasible, sol.omega, sol.cost, 1e-9)
        self._honest("cplex", case, raw.feasible, raw.omega, raw.cost, 1e-6)
        self._honest("daqp", case, dq.feasible, dq.omega, dq.cost, 1e-6)
        self.infeasible += not sol.feasible

    def _honest(self, name: str, case: tuple, feasible: bool, omega, cost: float, tol: float) -> None:
        """Count ``name`` dishonest when its cost is not what its wheel speeds really cost."""
        from platoon.problem.oracle import resimulate

        if not feasible:
            return
        state, leader = case[0], case[1]
        true = resimulate(self.params, state, leader, omega).cost
        if abs(true - cost) > tol * max(1.0, abs(cost)):
            self.dishonest[name] += 1


def bench_horizon(
    horizon: int,
    count: int = 300,
    seed: int = 0,
    progress: Callable[[], None] | None = None,
    chunk: int = 25,
    repeats: int = 5,
    obstacles: int = 0,
) -> BenchRow:
    """Benchmark one horizon on ``count`` seeded cases (``progress()`` called per case).

    ``obstacles`` > 0: that many obstacles in reach of every case (:func:`with_obstacles`).

    Each case is timed as the median of ``repeats`` solves; every enumeration repeat starts
    from the same state (``reset``: no repeat learns from another), every CPLEX repeat solves a
    model of its own.  The three solvers take the same cases in alternating chunks.  Each
    answer is re-simulated (:func:`platoon.problem.oracle.resimulate`, plain Python); the enumeration is
    compared with CPLEX (costs and feasibility) and DAQP with both.
    """
    from platoon.solvers.daqp import DAQPSolver  # optional dependency

    params = MPCParams(horizon=horizon)
    enum = HybridMPC(params)
    daqp = DAQPSolver(params)
    plain = random_cases(params, count, seed + 1000 * horizon)
    if obstacles:
        cases = with_obstacles(params, plain, obstacles, seed + 1000 * horizon + 7)
    else:
        cases = [(state, leader, None) for state, leader in plain]
    t_enum, t_cplex, t_daqp, t_daqp_all = [], [], [], []
    tally = _Tally(params)
    # Chunks of cases alternate between the solvers: the machine drifts, so all see the same
    # conditions, and none runs on caches another has just thrashed.
    for start in range(0, count, chunk):
        block = cases[start : start + chunk]
        miqp, times = _time_cplex(params, block, repeats)
        t_cplex.extend(times)
        peer, alone, with_build = _time_daqp(daqp, params, block, repeats)
        t_daqp.extend(alone)
        t_daqp_all.extend(with_build)
        sols, times = _time_enumeration(enum, block, repeats)
        t_enum.extend(times)
        for case, raw, dq, sol in zip(block, miqp, peer, sols):
            tally.compare(case, sol, raw, dq)
            if progress is not None:
                progress()
    qps, seqs, worst, mismatches = tally.qps, tally.seqs, tally.worst, tally.mismatches
    infeasible, dishonest = tally.infeasible, tally.dishonest
    ms = lambda a, q: float(np.percentile(np.asarray(a) * 1e3, q))  # noqa: E731
    return BenchRow(
        horizon=horizon,
        cases=count,
        infeasible=infeasible,
        enum_median_ms=ms(t_enum, 50),
        enum_p99_ms=ms(t_enum, 99),
        cplex_median_ms=ms(t_cplex, 50),
        cplex_p99_ms=ms(t_cplex, 99),
        daqp_median_ms=ms(t_daqp, 50),
        daqp_p99_ms=ms(t_daqp, 99),
        daqp_build_solve_median_ms=ms(t_daqp_all, 50),
        qps_per_step=float(np.mean(qps)),
        sequences_per_step=float(np.mean(seqs)),
        max_cost_diff=worst,
        feasibility_mismatches=mismatches,
        dishonest=sum(dishonest.values()),
        dishonest_by_backend=dishonest,
        obstacles=obstacles,
    )
