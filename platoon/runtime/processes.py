"""A run's processes: what each one runs, starting them with their logs, and ending them.

Every child is started in a session (process group) of its own and ended by its PID.
"""

from __future__ import annotations

import importlib.util
import logging
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

__all__ = [
    "Unit",
    "await_compile",
    "end_all",
    "kernels_cached",
    "popen",
    "process_state",
    "spawn",
    "warm_kernels",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Unit:
    """One process of a run: its label (log file, how a group is reported), its nodes, its command.

    ``names`` are the liveliness names of the nodes it runs (a controller group runs several);
    ``args`` its command line after ``python -m agents``.
    """

    label: str
    names: tuple[str, ...]
    args: tuple[str, ...]

    @property
    def robots(self) -> list[str]:
        """The robots whose commands this process sends (none for the world, camera, ...)."""
        return [
            n.removeprefix("controller-") for n in self.names if n == "leader" or n.startswith("controller-")
        ]


def popen(argv: list[str], log_path: Path, env: dict[str, str], append: bool = False) -> subprocess.Popen:
    """A child in its own session, its output in ``log_path`` (after what is there, if ``append``)."""
    out = open(log_path, "ab" if append else "wb")
    try:
        return subprocess.Popen(
            argv,
            stdout=out,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=env,
            start_new_session=True,
        )
    finally:
        out.close()


def spawn(
    name: str, args: list[str], env: dict[str, str], log_dir: Path, append: bool = False
) -> subprocess.Popen:
    """Start node process ``name`` (``python -m agents ARGS``), its output in ``<log_dir>/<name>.log``."""
    proc = popen([sys.executable, "-m", "agents", *args], log_dir / f"{name}.log", env, append)
    log.debug("started %s (pid %d)", name, proc.pid)
    return proc


#: The modules whose numba kernels are cached (``cache=True``).
COMPILED = ("platoon.solvers.kernels", "platoon.solvers.dense", "platoon.problem.compiled")

WARM = "from platoon.control.mpc import HybridMPC, MPCParams; HybridMPC(MPCParams())"


def kernels_cached() -> bool:
    """Whether the solver's compiled kernels are in numba's cache beside their sources.

    Looked up without importing numba (slow to import): the cache index files in the
    ``__pycache__`` folders of the modules in :data:`COMPILED`.
    """
    for module in COMPILED:
        spec = importlib.util.find_spec(module)
        if spec is None or spec.origin is None:
            return False
        source = Path(spec.origin)
        if not any((source.parent / "__pycache__").glob(f"{source.stem}.*.nbi")):
            return False
    return True


def warm_kernels(env: dict[str, str], log_dir: Path) -> subprocess.Popen | None:
    """Compile the kernels in one process before the controllers start, if not yet cached.

    On a fresh install every controller process would otherwise compile them at once (seconds
    of CPU each), and a long chain could miss ``run.startup_timeout``.
    """
    if kernels_cached():
        return None
    return popen([sys.executable, "-c", WARM], log_dir / "compile.log", env)


def await_compile(warm: subprocess.Popen, procs: dict[str, subprocess.Popen], timeout: float) -> None:
    """Wait for the kernels' compile, but no longer than ``timeout`` [s] or until a node dies.

    A node that died meanwhile is the supervisor's to report; a compile that failed or took too
    long leaves each controller to compile for itself (slower, same answers).
    """
    deadline = time.monotonic() + timeout
    while warm.poll() is None:
        if time.monotonic() > deadline or any(p.poll() is not None for p in procs.values() if p is not warm):
            log.warning("compiling the kernels: given up waiting (they compile per controller)")
            return
        time.sleep(0.02)
    if warm.returncode != 0:
        log.warning("compiling the kernels failed (exit %s): see compile.log", warm.returncode)


def end_all(procs: dict[str, subprocess.Popen], grace: float) -> list[str]:
    """End every node: ``grace`` seconds to finish on its own, then SIGTERM, then SIGKILL.

    A stopped node (SIGSTOP) can do nothing with the time given: it is killed at once.  Returns
    the names of the nodes that did not end by themselves.
    """
    ended: list[subprocess.Popen] = []
    for p in procs.values():
        if p.poll() is None and process_state(p) in ("T", "t"):
            log.warning("pid %d is stopped: killed", p.pid)
            p.kill()
            ended.append(p)
    deadline = time.monotonic() + grace
    for p in procs.values():
        left = deadline - time.monotonic()
        try:
            p.wait(timeout=max(left, 0.01))
        except subprocess.TimeoutExpired:
            pass
    for p in procs.values():
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
            ended.append(p)
    for p in procs.values():
        try:
            p.wait(timeout=2.0)
        except subprocess.TimeoutExpired:
            log.warning("pid %d ignored SIGTERM: killed", p.pid)
            p.kill()
            p.wait()
    return [n for n, p in procs.items() if p in ended]


def process_state(proc: subprocess.Popen) -> str:
    """The process's state letter from /proc (R, S, D, T: stopped, Z, ...); "" when gone or unknown."""
    try:
        with open(f"/proc/{proc.pid}/stat", encoding="ascii") as f:
            return f.read().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return ""
