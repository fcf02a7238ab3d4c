"""The fork server: a forked node looks, dies and reports like a spawned one (agents/zygote.py)."""

from __future__ import annotations

import os
import signal
import subprocess
import time

import pytest

from platoon.io.bus import free_port
from platoon.runtime.processes import Forked, ForkServer


def _common(run: str) -> list[str]:
    """The run and its config: the fork server's arguments (a node's, but for the endpoint)."""
    return ["--run", run, "--log-level", "INFO", "--set", "platoon.followers=3"]


def _node(kind: str, common: list[str], *more: str) -> list[str]:
    # Nobody listens on the endpoint: a node keeps trying to connect (bus.CONNECT_TIMEOUT), alive.
    return [kind, *common, "--connect", f"tcp/127.0.0.1:{free_port()}", *more]


def _env() -> dict[str, str]:
    return dict(os.environ, PLATOON_LAUNCHER_PID=str(os.getpid()))


@pytest.fixture
def server(tmp_path):
    made = []

    def make(common: list[str]) -> ForkServer:
        fs = ForkServer(common, _env(), tmp_path)
        made.append(fs)
        assert fs.wait_ready(120.0), (tmp_path / "zygote.log").read_text()
        return fs

    yield make
    for fs in made:
        fs.close()


def _cmdline(pid: int) -> str:
    with open(f"/proc/{pid}/cmdline", "rb") as f:
        return f.read().replace(b"\0", b" ").decode().strip()


def _ppid(pid: int) -> int:
    with open(f"/proc/{pid}/stat") as f:
        return int(f.read().rsplit(")", 1)[1].split()[1])


def test_a_forked_node_is_named_and_is_the_launchers_child(server, tmp_path):
    common = _common("fz1")
    fs = server(common)
    node = fs.fork(_node("controller", common, "--robot", "f1,f2"), tmp_path / "c.log", _env())
    assert isinstance(node, Forked)
    try:
        # Named as a spawned node is, kind, run and every robot written out; the server names none.
        deadline = time.monotonic() + 5
        while "--robot" not in _cmdline(node.pid) and time.monotonic() < deadline:
            time.sleep(0.01)  # named once it is the launcher's child
        line = _cmdline(node.pid)
        assert " -m agents controller --run fz1 " in line and line.endswith("--robot f1,f2"), line
        assert "--robot" not in _cmdline(fs.proc.pid) and "agents.zygote" in _cmdline(fs.proc.pid)
        # Reparented to this process (a child subreaper): waited for here, in a session of its own.
        deadline = time.monotonic() + 5
        while _ppid(node.pid) != os.getpid() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert _ppid(node.pid) == os.getpid()
        assert os.getsid(node.pid) == node.pid
        assert node.poll() is None
        node.send_signal(signal.SIGKILL)
        assert node.wait(timeout=5) == -signal.SIGKILL
        node.kill()  # reaped: signalling it again does nothing (its PID is no longer its own)
    finally:
        if node.poll() is None:
            node.kill()
            node.wait()


def test_a_forked_node_exits_as_a_spawned_one_and_logs_to_its_own_file(server, tmp_path):
    common = _common("fz2")
    fs = server(common)
    log = tmp_path / "bad.log"
    log.write_text("before\n")
    node = fs.fork(_node("controller", common, "--robot", "f9"), log, _env(), append=True)
    assert node is not None
    assert node.wait(timeout=10) == 2  # bad usage: exit 2, one line
    text = log.read_text()
    assert text.startswith("before\n") and "error: controller:" in text and "f9" in text
    with pytest.raises(subprocess.TimeoutExpired):
        Forked(fs.proc.pid, ["zygote"]).wait(timeout=0.05)  # one that runs on: waited for in vain


def test_a_forked_node_dies_with_its_launcher(tmp_path):
    """The launcher (here a child process) killed hard: the node it had forked ends too."""
    import sys

    script = f"""
import os, sys, time
from pathlib import Path
from platoon.runtime.processes import ForkServer
common = {_common("fz3")!r}
args = {_node("controller", _common("fz3"), "--robot", "f1")!r}
env = dict(os.environ, PLATOON_LAUNCHER_PID=str(os.getpid()))
fs = ForkServer(common, env, Path({str(tmp_path)!r}))
assert fs.wait_ready(120.0)
node = fs.fork(args, Path({str(tmp_path / "c.log")!r}), env)
print(node.pid, flush=True)
time.sleep(60)
"""
    launcher = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    pid = None
    try:
        assert launcher.stdout is not None
        pid = int(launcher.stdout.readline())
        deadline = time.monotonic() + 5
        while "--robot f1" not in _cmdline(pid) and time.monotonic() < deadline:
            time.sleep(0.01)  # named once it is the launcher's child
        assert "--robot f1" in _cmdline(pid)
        launcher.kill()
        launcher.wait()
        deadline = time.monotonic() + 5
        while os.path.exists(f"/proc/{pid}") and time.monotonic() < deadline:
            time.sleep(0.02)
        # Gone, or a zombie that init reaps: not running on.
        assert (
            not os.path.exists(f"/proc/{pid}")
            or "Z" in open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1][:3]
        )
    finally:
        if launcher.poll() is None:
            launcher.kill()
            launcher.wait()
        if pid is not None and os.path.exists(f"/proc/{pid}"):
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass


def test_a_kernel_cache_of_another_python_or_cpu_is_not_warm(tmp_path, monkeypatch):
    # Issue 35, item 9: any cache index file counted as warm, whatever Python or CPU wrote it.
    # The real indexes of this checkout (compiled as the session began), copied under each tag.
    import importlib.util
    import shutil
    import sys
    from pathlib import Path

    from platoon.runtime.processes import COMPILED, cache_folder, cpu_target, index_targets, kernels_cached

    here = f"py{sys.version_info.major}{sys.version_info.minor}"
    sources = [Path(importlib.util.find_spec(m).origin) for m in COMPILED]
    real = {s: list(cache_folder(s).glob(f"{s.stem}.*.{here}.nbi")) for s in sources}
    assert all(real.values()) and kernels_cached()
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path))
    assert not kernels_cached()
    for tag in ("py39", here):
        for source, indexes in real.items():
            folder = cache_folder(source)
            folder.mkdir(parents=True, exist_ok=True)
            for index in indexes:
                shutil.copy(index, folder / index.name.replace(here, tag))
        assert kernels_cached() == (tag == here), tag
    held = {t[1] for ix in real.values() for i in ix for t in index_targets(i)}
    assert cpu_target()[1] in held
    other = next(c for c in ("nehalem", "haswell", "skylake-avx512", "znver3") if c not in held)
    monkeypatch.setenv("NUMBA_CPU_NAME", other)
    assert not kernels_cached(), other  # compiled for other CPUs only: the controllers would compile


def test_a_cache_index_is_read_as_numba_reads_it(tmp_path):
    # The oracle: numba's own unpickling of the index (its entries' codegen magic tuples), for a
    # kernel compiled for two CPUs in two processes.
    import ast
    import sys

    from platoon.runtime.processes import index_targets

    (tmp_path / "k.py").write_text("import numba\n@numba.njit(cache=True)\ndef f(x):\n    return x + 1\n")
    for cpu in ("generic", "haswell"):
        env = {**os.environ, "NUMBA_CPU_NAME": cpu, "NUMBA_CACHE_DIR": str(tmp_path / "cache")}
        subprocess.run(
            [sys.executable, "-c", "import k; k.f(1); k.f(1.5)"], cwd=tmp_path, env=env, check=True
        )
    (index,) = (tmp_path / "cache").rglob("*.nbi")
    reader = "import numba, pickle, sys\nf = open(sys.argv[1], 'rb'); pickle.load(f)\n"
    reader += "print(repr(sorted({k[1] for k in pickle.loads(f.read())[1]})))"
    out = subprocess.run(
        [sys.executable, "-c", reader, str(index)], capture_output=True, text=True, check=True
    )
    want = set(ast.literal_eval(out.stdout))
    assert {t[1] for t in want} == {"generic", "haswell"}
    assert index_targets(index) == want


def test_a_recorder_still_writing_after_the_run_is_waited_for_not_ended(tmp_path):
    # Issue 35, item 11: on a loaded machine the recorder (nice 10) can lag the run by more than
    # the launcher's grace; it was then ended (SIGTERM, SIGKILL) with its backlog unwritten.
    import subprocess
    import sys

    from platoon.runtime.launcher import _writing
    from platoon.runtime.processes import end_all

    out = tmp_path / "r.mcap"
    writes = "import time\nf = open(%r, 'ab')\nfor _ in range(25):\n"
    writes += "    f.write(b'x'); f.flush(); time.sleep(0.1)\n"
    recorder = subprocess.Popen([sys.executable, "-c", writes % str(out)])
    idle = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    t0 = time.monotonic()
    ended = end_all({"recorder": recorder, "viewer": idle}, grace=0.5, busy=_writing(out))
    took = time.monotonic() - t0
    assert recorder.returncode == 0 and out.stat().st_size == 25  # it wrote to its end, by itself
    assert ended == ["viewer"] and idle.returncode != 0 and 2.0 < took < 6.0, (ended, took)


def test_the_kernels_compile_in_as_many_processes_as_there_are_cpus_to_use(tmp_path):
    # Issue 35, item 9: the compile was split in two whatever the CPUs this process may use.
    import sys

    from platoon.runtime.processes import COMPILE, compile_parts

    assert compile_parts(2) == list(COMPILE) == compile_parts(64)
    (one,) = compile_parts(1)
    assert all(part in one for part in COMPILE)  # every part, one after another
    # Under an affinity of one CPU (as `taskset -c 0` or a container's cpuset gives it):
    probe = "import os; os.sched_setaffinity(0, {0})\n"
    probe += "from platoon.runtime.processes import compile_parts, cores\n"
    probe += "print(cores(), len(compile_parts(cores())))"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["1", "1"]
