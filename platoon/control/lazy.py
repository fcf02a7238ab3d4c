"""The compiled kernels of :mod:`platoon.control.compiled`, imported on first use."""

from __future__ import annotations

from types import ModuleType

_module: ModuleType | None = None


def compiled() -> ModuleType:
    """The module :mod:`platoon.control.compiled`, imported (numba and all) on the first call."""
    global _module
    if _module is None:
        from platoon.control import compiled as module

        _module = module
    return _module
