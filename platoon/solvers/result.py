"""What every backend returns, and the shape of a backend (no solver is imported here)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from platoon.problem.tracking import TrackingData

__all__ = ["SequenceResult", "Backend"]


@dataclass
class SequenceResult:
    """Outcome of one backend solve; ``HybridMPC`` turns it into a :class:`Solution`.

    ``omega`` (N, 2) [rad/s] and ``sequence`` (extended modes) are None when infeasible.
    ``extra`` holds backend-specific figures; a ``solve_time`` [s] there replaces the
    ``HybridMPC`` wall time (CPLEX: its solve call alone).
    """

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
    #: False when a time budget ran out with sequences left: the best found so far
    optimal: bool = True
    extra: dict[str, Any] = field(default_factory=dict)


class Backend(Protocol):
    """A solver behind :class:`platoon.control.mpc.HybridMPC`: one step's data in, a result out."""

    def solve(
        self, data: TrackingData, previous: tuple[int, ...] | None = None, deadline: float | None = None
    ) -> SequenceResult:
        """The optimum over every mode sequence; ``previous`` is the last step's sequence.

        ``deadline`` (``time.perf_counter()`` [s]): stop searching then, with the best found so far
        (``optimal`` False); a backend that cannot stop early ignores it.
        """
        ...

    def reset(self) -> None:
        """Forget any warm-start state."""
        ...
