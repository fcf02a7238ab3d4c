"""What machine a recording was made on: CPU, its vector features, the BLAS kernels in use.

The controllers' answers are computed so that they do not depend on any of this (fixed-order
arithmetic, ProxSuite's generic build: docs/design.md, "The same bits on every CPU"); the
record says where a recording came from, so that a replay that does not match can say how
the two machines differ.
"""

from __future__ import annotations

import os
import platform

__all__ = ["machine_record", "differences"]

#: The CPU features that decide which kernels numpy, OpenBLAS, ProxSuite and libm pick.
_FEATURES = ("SSE42", "AVX", "FMA3", "AVX2", "AVX512F", "AVX512_SKX", "AVX512_ICL", "AVX512_SPR")


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _cpu_features() -> str:
    try:
        from numpy._core._multiarray_umath import __cpu_features__ as found  # type: ignore[import-not-found]
    except ImportError:  # another numpy layout: the record says so rather than failing
        return "unknown"
    return ",".join(f for f in _FEATURES if found.get(f))


def _blas_core() -> str:
    """The kernels OpenBLAS picked (its core name), as threadpoolctl reads them."""
    from threadpoolctl import threadpool_info

    cores = [str(i.get("architecture", "?")) for i in threadpool_info() if i.get("user_api") == "blas"]
    return ",".join(cores) or "none"


def machine_record() -> dict[str, str]:
    """The ``machine`` metadata record of a recording (string values, as MCAP metadata needs)."""
    record = {
        "cpu": _cpu_model(),
        "arch": platform.machine(),
        "cpu_features": _cpu_features(),
        "blas_core": _blas_core(),
        "libc": " ".join(platform.libc_ver()).strip() or "unknown",
    }
    for var in ("OPENBLAS_CORETYPE", "NUMBA_CPU_NAME", "NPY_DISABLE_CPU_FEATURES", "GLIBC_TUNABLES"):
        if os.environ.get(var):
            record[var] = os.environ[var]
    return record


def differences(recorded: dict[str, str], here: dict[str, str]) -> list[str]:
    """``key: recorded -> here`` for every key of either record whose values differ."""
    return [
        f"{key}: {recorded.get(key, '-')} -> {here.get(key, '-')}"
        for key in sorted(set(recorded) | set(here))
        if recorded.get(key) != here.get(key)
    ]
