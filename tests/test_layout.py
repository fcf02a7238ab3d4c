"""The wings keep their promises: the pure ones load none of the I/O libraries."""

import json
import subprocess
import sys

import pytest

IO_LIBRARIES = {"zenoh", "mcap", "pymunk", "typer", "matplotlib", "rich"}

#: module -> the libraries it may load beyond numpy (nothing of IO_LIBRARIES in any case)
PURE = {
    "platoon": set(),
    "platoon.mpc": set(),
    "platoon.config": set(),
    "platoon.control.controller": set(),
    "platoon.control.observation": set(),
    "platoon.sim": set(),
    "platoon.sim.layout": set(),
    "platoon.sim.camera": set(),
    "platoon.sim.loop": set(),
    "platoon.solvers.enumeration": {"proxsuite"},
    "platoon.solvers.cases": set(),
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


def test_old_module_paths_still_import_the_same_objects():
    import platoon.control.mpc
    import platoon.mpc
    import platoon.tools.launcher
    from platoon import FollowerController, HybridMPC, MPCParams, Solution, load_config
    from platoon.enumeration import EnumerationSolver, SequenceResult
    from platoon.launcher import launch
    from platoon.sim import simulate
    from platoon.world import platoon_layout

    assert platoon.mpc is platoon.control.mpc and launch is platoon.tools.launcher.launch
    assert HybridMPC is platoon.control.mpc.HybridMPC and MPCParams().horizon == 2
    assert callable(simulate) and callable(platoon_layout) and callable(load_config)
    assert {EnumerationSolver.__module__, SequenceResult.__module__} == {
        "platoon.solvers.enumeration",
        "platoon.solvers.result",
    }
    assert FollowerController.__module__ == "platoon.control.controller" and Solution.__name__ == "Solution"
    out = subprocess.run([sys.executable, "-m", "platoon.cli", "--help"], capture_output=True, text=True)
    assert out.returncode == 0 and "run" in out.stdout
