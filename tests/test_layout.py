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


def test_what_a_user_placed_stays_placed_and_the_shipped_configs_lay_out_as_before():
    # Issue 36, item 5: a figure-eight with K = 4 and leader.y = 0.72 given ran with the leader at
    # y = 0.90, the chain shifted up 0.18 m to fit, silently, while obstacles stayed put.
    import dataclasses

    import numpy as np
    import pytest

    from platoon.config import ConfigError, load_config
    from platoon.shipped import shipped_configs

    for name in shipped_configs():  # the oracle: "shift" is the layout as it was
        cfg = load_config(name)
        before = dataclasses.replace(cfg, platoon=dataclasses.replace(cfg.platoon, fit="shift"))
        (a, fa), (b, fb) = cfg.layout(), before.layout()
        assert np.array_equal(a, b) and fa == fb, name
    with pytest.raises(ConfigError, match=r"f4, behind the robot ahead, .* outside the camera field.*fit"):
        load_config("figure_eight", ["platoon.followers=4", "leader.y=0.72"])
    cfg = load_config("figure_eight", ["platoon.followers=3", "leader.y=0.72"])
    assert cfg.platoon.fit == "fixed" and cfg.layout()[0][0, 1] == 0.72 and cfg.layout_shift() == (0.0, 0.0)
    # Obstacles, or a waypoints path, are world coordinates: the chain is not moved off them.
    obs = ["world.obstacles=[{x=1.0,y=0.9,radius=0.04}]", "platoon.followers=1", "leader.x=0.3"]
    assert load_config(None, obs).platoon.fit == "fixed" and load_config(None, obs).layout()[0][0, 0] == 0.3
    with pytest.raises(ConfigError, match="f2, behind the robot ahead"):
        load_config(None, [*obs[:1], "platoon.followers=2", "leader.x=0.3"])
    assert load_config("maneuvers").platoon.fit == "fixed"
    # Asked for, or nothing placed: the chain moves in, and the run's header says by how much.
    moved = load_config(None, ["platoon.followers=10"])
    assert moved.platoon.fit == "shift" and moved.layout_shift()[0] > 1.0
    asked = load_config("figure_eight", ["platoon.followers=4", "leader.y=0.72", 'platoon.fit="shift"'])
    assert asked.layout()[0][0, 1] == pytest.approx(0.9) and asked.layout_shift()[1] == pytest.approx(0.18)
