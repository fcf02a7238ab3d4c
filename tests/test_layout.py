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
    for old in ("platoon.mpc", "platoon.cli", "platoon.launcher", "platoon.world"):
        with pytest.raises(ModuleNotFoundError):
            importlib.import_module(old)
    assert not list(
        here.joinpath("tools").glob("*.py")
    )  # (a folder left by an old checkout holds caches only)
    assert HybridMPC.__module__ == "platoon.control.mpc" and MPCParams().horizon == 2
    assert FollowerController.__module__ == "platoon.control.controller" and Solution.__name__ == "Solution"
    assert callable(load_config)
    out = subprocess.run(
        [sys.executable, "-m", "platoon.commands.cli", "--help"], capture_output=True, text=True
    )
    assert out.returncode == 0 and "run" in out.stdout


#: Functions allowed a body over 80 lines, and why (a comment at each says so too).
LONG_ON_PURPOSE = {
    "platoon/solvers/kernels.py:screen": "compiled kernel: one loop in one order (bits on every CPU)",
    "platoon/solvers/kernels.py:box_min": "compiled kernel: one loop in one order (bits on every CPU)",
}


def _bodies(root):
    """(body lines, "path:function") of every function, from the first statement after the docstring."""
    import ast

    for f in sorted([*root.joinpath("platoon").rglob("*.py"), *root.joinpath("agents").rglob("*.py")]):
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                body = node.body
                first = body[0]
                if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant):
                    body = body[1:]
                if body:
                    yield body[-1].end_lineno - body[0].lineno + 1, f"{f.relative_to(root)}:{node.name}"


def test_no_function_body_is_over_80_lines_but_the_compiled_kernels_listed():
    import pathlib

    root = pathlib.Path(__file__).resolve().parents[1]
    long = {name: n for n, name in _bodies(root) if n > 80}
    assert set(long) == set(LONG_ON_PURPOSE), long
