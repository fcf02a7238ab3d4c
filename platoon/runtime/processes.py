"""A run's processes: what each one runs, starting them with their logs, and ending them.

Every child is started in a session (process group) of its own and ended by its PID.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import logging
import os
import pickle
import pickletools
import selectors
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeAlias

from platoon.io.graph import cores

__all__ = [
    "Child",
    "ForkServer",
    "Forked",
    "await_compile",
    "cache_folder",
    "end_all",
    "kernels_cached",
    "own_code",
    "popen",
    "process_state",
    "spawn",
    "warm_kernels",
]

log = logging.getLogger(__name__)

#: The folder this platoon's packages (``platoon``, ``agents``) are imported from.
CODE_ROOT = str(Path(__file__).resolve().parents[2])


def own_code(env: dict[str, str] | None = None) -> dict[str, str]:
    """``env`` (default this process's) for a Python child that must run this platoon's code.

    ``python -m`` and ``-c`` put the child's working folder first on its path, before
    ``PYTHONPATH``: started from a folder that holds another platoon (a checkout, while an
    installed wheel runs), the child would import that one.  With ``PYTHONSAFEPATH`` the folder
    is not put first; it follows this code's folder on ``PYTHONPATH``, so a user's module there
    (a controller ``mymod:Cls``) is still found, as before.
    """
    out = dict(os.environ if env is None else env)
    out["PYTHONSAFEPATH"] = "1"
    try:
        here = [os.getcwd()]
    except OSError:  # a working folder that is gone: nothing there to import
        here = []
    given = [p for p in out.get("PYTHONPATH", "").split(os.pathsep) if p]
    out["PYTHONPATH"] = os.pathsep.join(dict.fromkeys([CODE_ROOT, *here, *given]))
    return out


class Forked:
    """A node forked by the :class:`ForkServer`, waited for as a child (``Popen``'s ways).

    The launcher is a child subreaper, so the node, once its fork-server parent's intermediate
    has exited, is this process's child: ``waitpid`` gives its exit code, and its PID cannot
    pass to another process until it is reaped here.
    """

    def __init__(self, pid: int, args: list[str]) -> None:
        self.pid, self.args = pid, args
        self.returncode: int | None = None

    def poll(self) -> int | None:
        """The exit code (negative: the signal), or None while it runs."""
        if self.returncode is None:
            try:
                pid, status = os.waitpid(self.pid, os.WNOHANG)
            except ChildProcessError:  # not ours to wait for: gone, its code unknown
                self.returncode = 1
                return self.returncode
            if pid == self.pid:
                self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        """Wait for the exit; ``subprocess.TimeoutExpired`` after ``timeout`` [s]."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while (code := self.poll()) is None:
            if deadline is not None and time.monotonic() >= deadline:
                raise subprocess.TimeoutExpired(self.args, timeout or 0.0)
            time.sleep(0.002)
        return code

    def send_signal(self, sig: int) -> None:
        """Signal the node, if it has not been reaped (its PID is still its own)."""
        if self.poll() is None:
            os.kill(self.pid, sig)

    def terminate(self) -> None:
        """SIGTERM."""
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        """SIGKILL."""
        self.send_signal(signal.SIGKILL)


#: A node's process: spawned, or forked by the fork server.
Child: TypeAlias = "subprocess.Popen[Any] | Forked"


def become_subreaper() -> bool:
    """Make this process a child subreaper (Linux), so forked nodes end up its children."""
    if not sys.platform.startswith("linux"):
        return False
    import ctypes

    pr_set_child_subreaper = 36
    return bool(ctypes.CDLL(None).prctl(pr_set_child_subreaper, 1, 0, 0, 0) == 0)


class ForkServer:
    """The launcher's end of ``python -m agents.zygote`` (:mod:`agents.zygote`).

    Parameters
    ----------
    common : list of str
        The run and its config: ``--run``, ``--config``, ``--set``..., ``--log-level``.
    env : dict
        Its environment (each node's comes with the request to fork it).
    log_dir : Path
        Where ``zygote.log`` goes.
    """

    def __init__(self, common: list[str], env: dict[str, str], log_dir: Path) -> None:
        become_subreaper()
        with open(log_dir / "zygote.log", "wb") as out:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "agents.zygote", *common],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=out,
                env=env,
                start_new_session=True,
            )
        self.ready: bool | None = None  # None: not known yet

    def _ask(self, request: dict[str, Any], timeout: float) -> dict[str, Any] | None:
        """Send one request line, read its answer; None if it cannot be sent or is not answered."""
        if not self.ready or self.proc.poll() is not None:
            return None
        assert self.proc.stdin is not None
        try:
            self.proc.stdin.write((json.dumps(request) + "\n").encode())
            self.proc.stdin.flush()
        except OSError:
            return None
        return self._answer(timeout)

    def _answer(self, timeout: float) -> dict[str, Any] | None:
        assert self.proc.stdout is not None
        with selectors.DefaultSelector() as sel:
            sel.register(self.proc.stdout, selectors.EVENT_READ)
            if not sel.select(timeout):
                return None
        line = self.proc.stdout.readline()
        try:
            return json.loads(line) if line else None
        except ValueError:
            return None

    def wait_ready(self, timeout: float) -> bool:
        """Whether it has imported the nodes' code within ``timeout`` [s] (it is ended if not)."""
        if self.ready is None:
            self.ready = bool((self._answer(timeout) or {}).get("ready"))
            if not self.ready:
                log.warning("the fork server is not ready (see zygote.log): nodes are spawned")
                self.close()
        return self.ready

    def load_solver(self, timeout: float) -> bool:
        """Have it build the run's solver (the kernels compiled if need be); whether it did.

        Nodes forked before this do not inherit the kernels, nodes forked after do.  It is
        ended if it cannot within ``timeout`` [s]: the nodes still to come are spawned.
        """
        if not self.ready:
            return False
        if (self._ask({"preload": "solver"}, timeout) or {}).get("ready") is not True:
            log.warning("the fork server could not build the solver (see zygote.log): nodes are spawned")
            self.close()
            return False
        return True

    def fork(
        self, args: list[str], log_path: Path, env: dict[str, str], append: bool = False
    ) -> Forked | None:
        """Fork the node ``python -m agents ARGS`` with ``env``; None if the fork server cannot."""
        if not self.ready:
            return None
        request = {"args": args, "log": str(log_path), "append": append, "env": env}
        answer = self._ask(request, 10.0) or {}
        if "pid" not in answer:
            log.warning("the fork server could not fork %s: %s", args[0], answer.get("error"))
            return None
        return Forked(int(answer["pid"]), [sys.executable, "-m", "agents", *args])

    def close(self) -> None:
        """End the fork server (its stdin closed; killed if it does not go)."""
        self.ready = False
        try:
            if self.proc.stdin is not None:
                self.proc.stdin.close()
            self.proc.wait(timeout=2.0)
        except (OSError, subprocess.TimeoutExpired):
            self.proc.kill()
            self.proc.wait()
        if self.proc.stdout is not None:
            self.proc.stdout.close()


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
    name: str,
    args: list[str],
    env: dict[str, str],
    log_dir: Path,
    append: bool = False,
    server: ForkServer | None = None,
) -> Child:
    """Start node process ``name`` (``python -m agents ARGS``), its output in ``<log_dir>/<name>.log``.

    Forked by ``server`` when there is one that can (imports paid once), else spawned.
    """
    forked = server.fork(args, log_dir / f"{name}.log", env, append) if server is not None else None
    proc: Child = forked or popen(
        [sys.executable, "-m", "agents", *args], log_dir / f"{name}.log", env, append
    )
    log.debug("%s %s (pid %d)", "forked" if forked else "started", name, proc.pid)
    return proc


#: The modules whose numba kernels are cached (``cache=True``).
COMPILED = ("platoon.solvers.kernels", "platoon.solvers.dense", "platoon.problem.compiled")

#: What compiles the kernels on a fresh install: disjoint parts (numba writes one cache file per
#: kernel) of about the same work each, side by side on as many CPUs as this process may use.
COMPILE = (
    "from platoon.solvers.kernels import warm_up; warm_up()",
    "from platoon.solvers.dense import warm_up; warm_up()\n"
    "from platoon.control.mpc import MPCParams, load_step_kernels; load_step_kernels(MPCParams())",
)


def compile_parts(cpus: int) -> list[str]:
    """:data:`COMPILE` in at most ``cpus`` programs: parts beyond the CPUs run one after another.

    Two compilers on one CPU would only share it, and each pays numba's import.
    """
    n = max(1, min(cpus, len(COMPILE)))
    return ["\n".join(COMPILE[i::n]) for i in range(n)]


def kernels_cached() -> bool:
    """Whether the solver's compiled kernels are in numba's cache, for this Python and this CPU.

    Looked up without importing numba (slow to import): the cache index files of the modules in
    :data:`COMPILED` for this Python (numba names them ``<module>.<function>-<line>.py311.nbi``),
    in the folder numba would use (:func:`cache_folder`), each holding an entry compiled for the
    CPU numba targets here (:func:`cpu_target`; a cache shared by machines holds every CPU's).
    """
    tag = f"py{sys.version_info.major}{sys.version_info.minor}"
    target: tuple[str, ...] | None = None
    for module in COMPILED:
        spec = importlib.util.find_spec(module)
        if spec is None or spec.origin is None:
            return False
        source = Path(spec.origin)
        indexes = list(cache_folder(source).glob(f"{source.stem}.*.{tag}.nbi"))
        if not indexes:
            return False
        target = target or cpu_target()
        if not all(target in index_targets(index) for index in indexes):
            return False
    return True


#: CPUs numba compiles without AVX for by default (``numba.core.config``'s ``avx_default``)
_SLOW_AVX = frozenset({"corei7-avx", "core-avx-i", "sandybridge", "ivybridge", "nocona"})


def cpu_target() -> tuple[str, str, str]:
    """The target triple, CPU name and features numba compiles for here (``magic_tuple``).

    As numba reads them: ``NUMBA_CPU_NAME``, ``NUMBA_CPU_FEATURES`` (empty for ``generic``) and
    ``NUMBA_ENABLE_AVX``, else the host's as LLVM sees it (llvmlite: a fraction of numba's import).
    """
    import llvmlite.binding as ll  # type: ignore[import-untyped]  # only when there is a cache to check

    name = os.environ.get("NUMBA_CPU_NAME") or ll.get_host_cpu_name()
    features = os.environ.get("NUMBA_CPU_FEATURES")
    if features is None and name.lower() == "generic":
        features = ""
    if features is None:
        host = ll.get_host_cpu_features()
        avx = os.environ.get("NUMBA_ENABLE_AVX")
        # numba's default: no AVX on the CPUs where LLVM's AVX code is known to be slow
        if avx == "0" or (
            avx is None and name in {"corei7-avx", "core-avx-i", "sandybridge", "ivybridge", "nocona"}
        ):
            for k in host:
                if k.startswith("avx"):
                    host[k] = False
        features = host.flatten()
    return ll.get_process_triple(), name, features


def index_targets(index: Path) -> set[tuple[str, ...]]:
    """The (triple, CPU name, features) a numba cache index holds entries for.

    Read from the index's pickle opcodes, never unpickled (that would import numba): an entry's
    key ends with its codegen's three strings, then the source's sha256 stamps.
    """
    try:
        with open(index, "rb") as f:
            pickle.load(f)  # numba's version, a plain string
            texts = _pickled_strings(f.read())
    except (OSError, pickle.UnpicklingError, ValueError, EOFError):
        return set()
    return {
        tuple(texts[i - 3 : i])
        for i in range(3, len(texts))
        if _sha256(texts[i]) and not _sha256(texts[i - 1])
    }


def _pickled_strings(data: bytes) -> list[str]:
    """The strings a pickle pushes, in order, a memo's reuse of one included (as :mod:`pickletools` reads)."""
    memo: dict[int, str | None] = {}
    texts: list[str] = []
    last: str | None = None
    for op, arg, _ in pickletools.genops(data):
        if op.name == "MEMOIZE":
            memo[len(memo)] = last
        elif op.name in ("PUT", "BINPUT", "LONG_BINPUT"):
            memo[int(str(arg))] = last
        elif op.name in ("GET", "BINGET", "LONG_BINGET"):
            last = memo.get(int(str(arg)))
            if last is not None:
                texts.append(last)
        elif isinstance(arg, str) and "UNICODE" in op.name:
            last = arg
            texts.append(arg)
        elif op.stack_after:
            last = None  # anything else pushed: not a string to remember
    return texts


def _sha256(text: str) -> bool:
    return len(text) == 64 and all(c in "0123456789abcdef" for c in text)


def cache_folder(source: Path) -> Path:
    """The folder numba caches the kernels of ``source`` in (as ``numba.core.caching`` picks it).

    ``NUMBA_CACHE_DIR`` if set, else the ``__pycache__`` beside the source if it can be written
    (a checkout, a user's install), else the user's cache folder (a read-only install).
    """
    folder = os.path.dirname(os.path.abspath(source))
    sub = f"{os.path.basename(folder)}_{hashlib.sha1(folder.encode()).hexdigest()}"
    if os.environ.get("NUMBA_CACHE_DIR"):
        return Path(os.environ["NUMBA_CACHE_DIR"]) / sub
    beside = Path(folder) / "__pycache__"
    if os.access(beside if beside.exists() else folder, os.W_OK):
        return beside
    if sys.platform == "darwin":
        return Path.home() / "Library" / "Caches" / "numba" / sub
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "numba" / sub


def warm_kernels(env: dict[str, str], log_dir: Path) -> list[subprocess.Popen]:
    """Compile the kernels before the controllers start, if not yet cached: the compilers.

    On a fresh install every controller process would otherwise compile them at once (seconds
    of CPU each), and a long chain could miss ``run.startup_timeout``.  The parts of
    :data:`COMPILE` compile side by side, ``compile-1.log``, ``compile-2.log`` their output.
    """
    if kernels_cached():
        return []
    parts = compile_parts(cores())
    logs = [log_dir / f"compile-{i}.log" for i in range(1, len(parts) + 1)]
    return [popen([sys.executable, "-c", code], out, env) for code, out in zip(parts, logs)]


def await_compile(warms: list[subprocess.Popen], procs: dict[str, Child], timeout: float) -> None:
    """Wait for the kernels' compile, but no longer than ``timeout`` [s] or until a node dies.

    A node that died meanwhile is the supervisor's to report; a compile that failed or took too
    long leaves each controller to compile for itself (slower, same answers).  The compilers
    still running then are ended.
    """
    deadline = time.monotonic() + timeout
    nodes = [p for p in procs.values() if p not in warms]
    while any(w.poll() is None for w in warms):
        if time.monotonic() > deadline or any(p.poll() is not None for p in nodes):
            log.warning("compiling the kernels: given up waiting (they compile per controller)")
            break
        time.sleep(0.02)
    for w in warms:
        if w.poll() is None:
            w.kill()
            w.wait()
        elif w.returncode != 0:
            log.warning("compiling the kernels failed (exit %s): see compile-*.log", w.returncode)


#: [s] at most, past the grace, that a node still making progress (:func:`end_all`) is waited for
BUSY_LIMIT = 300.0


def end_all(procs: dict[str, Child], grace: float, busy: Callable[[str], bool] | None = None) -> list[str]:
    """End every node: ``grace`` seconds to finish on its own, then SIGTERM, then SIGKILL.

    A node for which ``busy(name)`` says it is still making progress (the recorder writing a
    backlog a loaded machine left it) is waited for past the grace, as long as it goes on (up to
    :data:`BUSY_LIMIT`): what it writes is the run's.  A stopped node (SIGSTOP) can do nothing
    with the time given: it is killed at once.  Returns the names of the nodes that did not end
    by themselves.
    """
    ended: list[Child] = []
    for p in procs.values():
        if p.poll() is None and process_state(p) in ("T", "t"):
            log.warning("pid %d is stopped: killed", p.pid)
            p.kill()
            ended.append(p)
    deadline = time.monotonic() + grace
    limit = deadline + BUSY_LIMIT
    for name, p in procs.items():
        while True:
            left = deadline - time.monotonic()
            try:
                p.wait(timeout=max(left, 0.01))
                break
            except subprocess.TimeoutExpired:
                if busy is None or time.monotonic() > limit or not busy(name):
                    break
                log.info("%s is still at work after the run's end: waited for", name)
                deadline = time.monotonic() + 0.5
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


def process_state(proc: Child) -> str:
    """The process's state letter from /proc (R, S, D, T: stopped, Z, ...); "" when gone or unknown."""
    try:
        with open(f"/proc/{proc.pid}/stat", encoding="ascii") as f:
            return f.read().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return ""
