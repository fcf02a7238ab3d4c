"""The same answers on every CPU: whatever kernels OpenBLAS, numba and ProxSuite would pick.

Our users' CPUs differ (Intel and AMD, AVX2 and AVX-512).  OpenBLAS picks its kernels per CPU
and ``OPENBLAS_CORETYPE`` forces others on this one (Prescott and Sandybridge: no FMA; Haswell:
AVX2 and FMA), so a product that goes through BLAS shows here what another machine would do.
``NUMBA_CPU_NAME=generic`` compiles the kernels for a baseline x86-64 instead of this CPU.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from platoon.solvers import dense

ROOT = Path(__file__).resolve().parents[2]
GOLDEN = sorted((ROOT / "recordings" / "golden").glob("*.mcap"))

#: Environments that make this machine compute as others would (each forces other kernels).
ELSEWHERE = [
    {"OPENBLAS_CORETYPE": "Prescott"},
    {"OPENBLAS_CORETYPE": "Sandybridge"},
    {"OPENBLAS_CORETYPE": "Haswell"},
    {"NUMBA_CPU_NAME": "generic"},
]

#: Solves seeded random cases at every horizon and prints one hash of every answer's bits, then
#: replays each golden recording (argv) and prints whether every command matched exactly.
ANSWERS = """
import hashlib, sys, numpy as np
from threadpoolctl import threadpool_info
from platoon.control.mpc import HybridMPC
from platoon.problem.params import MPCParams
from platoon.io.recording import read_recording
from platoon.studies.cases import random_cases
from platoon.solvers.sequence_qp import proxsuite_build
from platoon.analysis.replay import replay
h = hashlib.sha256()
for N in (1, 2, 3, 4, 5, 6):
    p = MPCParams(horizon=N)
    mpc = HybridMPC(p)
    for state, leader in random_cases(p, 30, 3):
        mpc.reset()
        sol = mpc.solve(state, leader)
        h.update(sol.omega.tobytes() + np.float64(sol.cost).tobytes())
core = [i["architecture"] for i in threadpool_info() if i["user_api"] == "blas"][0]
exact = [replay(read_recording(path)) for path in sys.argv[1:]]
exact = all(r.matched and max(r.max_error.values()) == 0.0 for r in exact)
print(core, proxsuite_build(), h.hexdigest(), exact)
"""


def _env(extra: dict[str, str]) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_CORETYPE", "NUMBA_CPU_NAME")}
    return {**env, **extra}


def _answers(extra: dict[str, str]) -> list[str]:
    """(BLAS core, ProxSuite build, answers' hash, goldens exact) of a process under ``extra``."""
    args = [sys.executable, "-c", ANSWERS, *map(str, GOLDEN)]
    out = subprocess.run(args, capture_output=True, text=True, env=_env(extra), cwd=ROOT, timeout=600)
    assert out.returncode == 0, out.stderr
    return out.stdout.split()


@pytest.mark.slow
def test_answers_and_goldens_have_the_same_bits_whatever_kernels_are_picked():
    assert len(GOLDEN) >= 2
    _, build, digest, exact = _answers({})
    assert build == "generic" and exact == "True"
    cores = set()
    for extra in ELSEWHERE:
        core, _, other, exact = _answers(extra)
        if "OPENBLAS_CORETYPE" in extra:
            cores.add(core)
        assert other == digest, extra  # every answer's bits
        assert exact == "True", extra  # the goldens replay exactly
    assert len(cores) == 3  # three kernel sets really ran (OpenBLAS names Prescott "Katmai")


def test_proxsuite_runs_its_generic_build_and_says_so_when_it_cannot():
    from platoon.solvers.sequence_qp import proxsuite_build

    assert proxsuite_build() == "generic"
    # A process that imported ProxSuite itself first gets its CPU's build, and a warning.
    first = "import proxsuite, warnings; warnings.simplefilter('error'); import platoon.solvers.sequence_qp"
    out = subprocess.run([sys.executable, "-c", first], capture_output=True, text=True)
    import proxsuite.instructionset as check  # the real check, back in place after our import

    if check.has_AVX2():
        assert out.returncode != 0 and "vectorised build" in out.stderr
    else:
        assert out.returncode == 0, out.stderr


def test_fixed_order_products_agree_with_numpy(rng):
    M = rng.normal(size=(7, 30, 12))
    G = np.empty((7, 12, 12))
    dense.gram(M, G)
    np.testing.assert_allclose(G, np.einsum("ski,skj->sij", M, M), rtol=1e-13, atol=1e-13)
    assert np.array_equal(G, G.transpose(0, 2, 1))
    x, b, c = rng.normal(size=12), rng.normal(size=12), rng.normal(size=30)
    out = np.empty(30)
    dense.matvec(M[0], x, out)
    np.testing.assert_allclose(out, M[0] @ x, rtol=1e-13, atol=1e-13)
    assert dense.quad_cost(2.0, b, G[0], x) == pytest.approx(2.0 - 2 * b @ x + x @ G[0] @ x, rel=1e-12)
    assert dense.residual_sq(M[0], x, c) == pytest.approx(float((M[0] @ x - c) @ (M[0] @ x - c)), rel=1e-12)


def _kkt_oracle(G, b, A, target):
    """The equality-constrained minimiser of x'Gx - 2b'x by numpy's least squares."""
    n, m = len(b), len(A)
    K = np.block([[G, A.T], [A, np.zeros((m, m))]])
    return np.linalg.lstsq(K, np.concatenate([b, target]), rcond=None)[0][:n]


def test_polish_lands_on_the_optimum_with_dependent_active_rows(rng):
    # min |x - x*|^2 with two copies of the row x0 + x1 <= 1 (dependent) and x2 <= 0.2 active.
    n = 4
    G = np.eye(n)
    target = np.array([0.9, 0.9, 0.5, -0.1])
    b = G @ target
    C = np.array([[1.0, 1.0, 0, 0], [1.0, 1.0, 0, 0], [0, 0, 1.0, 0]])
    lo, hi = np.full(3, -1e20), np.array([1.0, 1.0, 0.2])
    wlo, whi = np.full(n, -2.0), np.full(n, 2.0)
    rough = np.array([0.5 + 3e-8, 0.5 - 1e-8, 0.2 - 2e-8, -0.1 + 1e-7])  # an approximate answer
    z = np.array([0.2, 0.2, 0.6, 0, 0, 0, 0])
    x, polished = dense.polish(rough, z, G, b, C, lo, hi, wlo, whi, 1e-9)
    assert polished
    want = _kkt_oracle(G, b, C[[0, 2]], hi[[0, 2]])
    np.testing.assert_allclose(x, want, atol=1e-15)
    np.testing.assert_allclose(x, [0.5, 0.5, 0.2, -0.1], atol=1e-15)


def test_polish_keeps_the_answer_it_cannot_improve():
    # min |x - (1, 1)|^2, x0 <= 0.5, box [-2, 2]: multipliers that wrongly call x1's upper bound
    # active give a candidate with a wrong-signed multiplier that costs more: the answer stays.
    G, b = np.eye(2), np.array([1.0, 1.0])
    C = np.array([[1.0, 0.0]])
    rough = np.array([0.5, 1.0])
    z = np.array([0.5, 0.0, 1.0])
    args = (G, b, C, np.array([-1e20]), np.array([0.5]), np.full(2, -2.0), np.full(2, 2.0), 1e-9)
    x, polished = dense.polish(rough, z, *args)
    assert not polished and np.array_equal(x, rough)
    x, polished = dense.polish(rough + 1e-8, np.array([0.5, 0.0, 0.0]), *args)
    assert polished and np.array_equal(x, rough)  # the right active set: exactly the optimum


def test_no_kernel_is_compiled_with_fast_math():
    # fastmath lets LLVM reorder sums and fuse multiply-adds, whose bits then depend on the CPU.
    sources = [*(ROOT / "platoon").rglob("*.py"), *(ROOT / "agents").rglob("*.py")]
    assert [p.name for p in sources if "fastmath" in p.read_text()] == []
