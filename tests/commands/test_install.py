"""The wheel, installed outside the checkout, runs: configs ship as package data."""

from __future__ import annotations

import os
import shlex
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

from platoon.io.recording import read_recording

#: One worker builds the wheel for both tests (``--dist loadgroup``).
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("wheel")]

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """A fresh venv with the project's wheel installed (not editable); returns its bin folder.

    The wheel's dependencies are this environment's (a path entry to its site-packages) rather
    than a second download; the platoon that runs is the wheel's, which the test checks.
    """
    base = tmp_path_factory.mktemp("wheel")
    wheels = base / "dist"
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(wheels), str(ROOT)],
        check=True,
        timeout=300,
        capture_output=True,
    )
    (wheel,) = wheels.glob("platoon-*.whl")
    venv = base / "venv"
    # No pip of its own (ensurepip costs seconds): this environment's pip installs into it.
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    py = venv / "bin" / "python"
    purelib = subprocess.run(
        [str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout.strip()
    # This environment's packages on the new one's path, with their own .pth hooks (proxsuite's
    # cmeel prefix) but not the editable install of the checkout.
    ours = Path(sysconfig.get_paths()["purelib"])
    hooks = [
        line
        for pth in sorted(ours.glob("*.pth"))
        if not pth.name.startswith("__editable__")
        for line in pth.read_text().splitlines()
        if line.strip()
    ]
    Path(purelib, "deps-of-the-test-env.pth").write_text("\n".join([str(ours), *hooks]) + "\n")
    subprocess.run(
        [sys.executable, "-m", "pip", "--python", str(py), "install", "-q", "--no-deps", str(wheel)],
        check=True,
        timeout=300,
    )
    return venv / "bin"


def _run(argv: list[str], cwd: Path, timeout: float = 180) -> subprocess.CompletedProcess:
    """``argv`` run in ``cwd``, its output captured as text (a wide terminal: paths are not cut)."""
    env = {**os.environ, "COLUMNS": "400"}
    return subprocess.run(
        [str(a) for a in argv], cwd=cwd, capture_output=True, text=True, timeout=timeout, env=env
    )


def test_the_wheel_runs_from_an_empty_folder(installed, tmp_path):
    where = subprocess.run(
        [str(installed / "python"), "-c", "import platoon; print(platoon.__file__)"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    assert str(installed.parent) in where, where  # the wheel's platoon, not the checkout's
    # On a terminal (script(1) gives it one), as a newcomer's first run: its progress says why
    # the start takes longer.
    command = shlex.join([str(installed / "platoon"), "run", "--duration", "3"])
    out = _run(["script", "-qec", command, "/dev/null"], tmp_path)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "compiling the solver (first run here)" in out.stdout
    assert len(list((tmp_path / "recordings").glob("*.mcap"))) == 1
    # A fresh install: the kernels compiled once, by the launcher's two compilers side by side
    # before the controllers were forked, into the installed package's numba cache.
    logs = list((tmp_path / "recordings").glob("*.logs"))
    assert len(logs) == 1 and "compiling the solver's kernels" in (logs[0] / "launcher.log").read_text()
    assert sorted(p.name for p in logs[0].glob("compile-*.log")) == ["compile-1.log", "compile-2.log"]
    package = Path(where.strip()).parent
    assert list((package / "solvers" / "__pycache__").glob("kernels.screen-*.nbi"))
    assert list((package / "problem" / "__pycache__").glob("compiled.table-*.nbi"))
    help_ = _run([installed / "platoon", "node", "--help"], tmp_path, timeout=60)
    assert help_.returncode == 0 and "--connect" in help_.stdout
    configs = _run([installed / "platoon", "configs"], tmp_path, timeout=60)
    assert configs.returncode == 0 and "long_chain" in configs.stdout and "site-packages" in configs.stdout
    # The local engine, its file written by the wheel's own writer process (agents.writer).
    demo = _run(
        [installed / "platoon", "demo", "--duration", "3", "--record", "d.mcap"], tmp_path, timeout=120
    )
    assert demo.returncode == 0, demo.stdout + demo.stderr
    assert (tmp_path / "d.mcap").stat().st_size > 10_000 and (tmp_path / "d.logs" / "summary.json").exists()


def test_the_wheel_runs_from_a_read_only_install(installed, tmp_path):
    """The install folder mounted read-only (a mount namespace of its own: root writes through
    permissions): nothing of a run writes there; numba keeps its cache in the user's folder."""
    venv = installed.parent
    home = tmp_path / "home"
    home.mkdir()
    script = (
        f"mount --bind {venv} {venv} && mount -o remount,bind,ro {venv} && "
        f"! touch {venv}/probe 2>/dev/null && "
        f"HOME={home} {installed / 'platoon'} run --duration 3 --set run.fork_server=true && "
        f"HOME={home} {installed / 'platoon'} run --duration 3"
    )
    out = _run(["unshare", "--mount", "--propagation", "private", "sh", "-c", script], tmp_path, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    assert len(list((tmp_path / "recordings").glob("*.mcap"))) == 2
    assert not (venv / "probe").exists()
    # The kernels' cache could not go beside the sources: it went to the user's cache folder,
    # where the second run found it (no compilers started).
    assert list(home.glob(".cache/numba/**/kernels.screen-*.nbi"))
    first, second = sorted((tmp_path / "recordings").glob("*.logs"))
    assert len(list(first.glob("compile-*.log"))) == 2 and not list(second.glob("compile-*.log"))


def test_a_run_started_in_a_folder_holding_another_platoon_runs_the_wheels(installed, tmp_path):
    """``python -m`` puts its working folder first on the path: a run started in a checkout (any
    folder with ``platoon/`` and ``agents/``) had its node processes, writer and compilers import
    that one, not the wheel the launcher runs.  Here the folder's packages refuse to be imported."""
    for package in ("platoon", "agents"):
        (tmp_path / package).mkdir()
        (tmp_path / package / "__init__.py").write_text(f'raise ImportError("the folder\'s {package}")\n')
    commands = {}
    for engine in ("processes", "local"):
        record = tmp_path / f"{engine}.mcap"
        argv = [installed / "platoon", "run", "-k", "3", "--duration", "2", "--seed", "3"]
        out = _run([*argv, "--engine", engine, "--record", record], tmp_path, timeout=180)
        assert out.returncode == 0, out.stdout + out.stderr
        rec = read_recording(record)
        commands[engine] = [
            (topic.rsplit("/", 1)[-1], lt, raw)
            for topic in sorted(rec.channels)
            if "/cmd/" in topic
            for lt, raw in rec.messages.raw(topic)
        ]
    assert {robot for robot, _, _ in commands["local"]} == {"leader", "f1", "f2", "f3"}
    assert commands["processes"] == commands["local"]
