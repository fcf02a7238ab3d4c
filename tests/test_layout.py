"""The wings keep their promises: the pure ones load none of the I/O libraries."""

import json
import subprocess
import sys

import pytest

IO_LIBRARIES = {"zenoh", "mcap", "pymunk", "typer", "matplotlib", "rich"}

#: module -> the libraries it may load beyond numpy (nothing of IO_LIBRARIES in any case)
PURE = {
    "platoon": set(),
    "platoon.config": set(),
    "platoon.control.controller": set(),
    "platoon.control.observation": set(),
    "platoon.sim": set(),
    "platoon.problem.layout": set(),
    "platoon.problem.model": set(),
    "platoon.problem.tracking": set(),
    "platoon.sim.camera": set(),
    "platoon.sim.loop": set(),
    "platoon.solvers.enumeration": {"proxsuite"},
    "platoon.studies.cases": set(),
    "platoon.io.transport": set(),
    "platoon.io.messages": set(),
    "agents.controller": set(),
}


def loaded_by(module: str) -> set[str]:
    code = f"import sys, json, {module}; print(json.dumps(sorted({{m.split('.')[0] for m in sys.modules}})))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return set(json.loads(out.stdout))


@pytest.mark.parametrize("module", sorted(PURE))
def test_pure_modules_load_no_io_library(module):
    loaded = loaded_by(module)
    assert not loaded & IO_LIBRARIES, loaded & IO_LIBRARIES
    assert "proxsuite" not in loaded or "proxsuite" in PURE[module]


def test_the_controller_node_loads_no_pymunk_even_with_its_bus():
    # agents.controller's shell imports Zenoh only when it opens its bus: with it, still no pymunk.
    loaded = loaded_by("agents.controller, platoon.io.bus")
    assert "zenoh" in loaded and not loaded & {"pymunk", "mcap", "typer", "matplotlib"}


def test_one_path_per_module_and_the_public_names_stay():
    import importlib
    import pathlib

    import platoon
    from platoon import FollowerController, HybridMPC, MPCParams, Solution, load_config

    here = pathlib.Path(platoon.__file__).parent
    assert sorted(p.name for p in here.glob("*.py")) == [
        "__init__.py",
        "config.py",
        "errors.py",
        "shipped.py",
    ]
    for old in ("platoon.mpc", "platoon.cli", "platoon.launcher", "platoon.world", "platoon.tools"):
        with pytest.raises(ModuleNotFoundError):
            importlib.import_module(old)
    assert HybridMPC.__module__ == "platoon.control.mpc" and MPCParams().horizon == 2
    assert FollowerController.__module__ == "platoon.control.controller" and Solution.__name__ == "Solution"
    assert callable(load_config)
    out = subprocess.run(
        [sys.executable, "-m", "platoon.commands.cli", "--help"], capture_output=True, text=True
    )
    assert out.returncode == 0 and "run" in out.stdout
