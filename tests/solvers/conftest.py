"""Fixtures of the solver tests: DAQP as the independent oracle of one sequence's QP."""

from __future__ import annotations

import daqp  # a test extra: the oracle must be there
import numpy as np
import pytest


@pytest.fixture
def sequence_optimum():
    """``optimum(solver, st, s)``: DAQP's exit flag and optimum (inf unless solved) of sequence ``s``.

    The QP is the enumeration's own for that sequence at step ``st`` (``solver._prepare``), scaled
    as ProxSuite gets it, so the oracle sees the same rows and the same wheel box.
    """

    def optimum(solver, st, s: int) -> tuple[int, float]:
        p = solver.params
        n = 2 * p.horizon
        C, lo, hi = solver._rows(int(s), st)
        scale = 1.0 / st.G[s].diagonal().max()
        x, _, flag, _ = daqp.solve(
            2.0 * scale * st.G[s],
            -2.0 * scale * st.b[s],
            np.ascontiguousarray(C),
            np.concatenate([np.full(n, p.omega_max), np.minimum(hi, 1e30)]),
            np.concatenate([np.full(n, p.omega_min), np.maximum(lo, -1e30)]),
            np.zeros(n + len(C), dtype=np.int32),
        )
        if flag != 1:
            return flag, np.inf
        x = np.asarray(x)
        return flag, float(st.cc - 2.0 * st.b[s] @ x + x @ st.G[s] @ x)

    return optimum
