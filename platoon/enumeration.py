"""Old path of :mod:`platoon.solvers.enumeration` (split into boxqp, sequence_qp and result)."""

from platoon.solvers.boxqp import box_qp, box_qp_patterns
from platoon.solvers.enumeration import EnumerationSolver, relative_sequences
from platoon.solvers.result import SequenceResult

__all__ = ["EnumerationSolver", "SequenceResult", "box_qp", "box_qp_patterns", "relative_sequences"]
