"""The fork server: one process that imports every node's code once and forks the nodes from it.

A node started as ``python -m agents KIND ...`` pays its interpreter, numpy, Zenoh, pymunk and,
for a controller, numba's import and the load of the solver's compiled kernels: about a second
of CPU each, so a chain of ten on two cores spent most of its start-up importing.  The launcher
starts this process instead (``python -m agents.zygote --run ID ...``, the common arguments of
the run's nodes, no robot), which imports all of it and builds the run's solver once, then
forks each node it is asked for.  A forked node is the node it would have been:

- its command line reads ``python -m agents KIND --run ID ... --robot f1,f2`` (setproctitle), so
  ``ps`` and ``pgrep`` find it by kind, run and robot, as a spawned one;
- it is a child of the launcher (the launcher is a child subreaper: the fork server forks twice
  and the intermediate exits), which waits for it, signals it and sees its exit code;
- it dies with its launcher (``PR_SET_PDEATHSIG``, once it is the launcher's child), runs in a
  session of its own, its output in its own log, its stdin ``/dev/null``;
- it runs ``agents.__main__.main`` with the arguments it was asked for: the same code, the same
  kernels (loaded from the same cache), the same bits.

Protocol, one JSON line each way: the launcher writes ``{"args": [...], "log": PATH, "append":
bool, "env": {...}}`` (the node's environment: the run's credentials folder is made after the fork
server starts); the fork server answers ``{"pid": N}`` (or ``{"error": "..."}``).  It says
``{"ready": "nodes"}`` once the nodes' code is imported, builds the run's solver on
``{"preload": "solver"}`` and says ``{"ready": true}`` (:func:`serve`), and ends when its stdin
closes.  It never opens a Zenoh session (a forked child must not inherit Zenoh's threads).
"""

from __future__ import annotations

import argparse
import gc
import json
import logging
import os
import signal
import sys
import time
from typing import Any

import setproctitle

from agents.__main__ import LOG_LEVELS, die_with_launcher, setup_logging
from agents.__main__ import main as node_main
from platoon.runtime.processes import kernels_cached

log = logging.getLogger("agents.zygote")

#: How long [s] a forked node waits to become the launcher's child (its parent exits at once).
REPARENT_TIMEOUT = 5.0


def preload_nodes() -> None:
    """Import every node's modules (the solver's compiled kernels are loaded later)."""
    from agents import camera, controller, leader, radio, recorder, viewer, world  # noqa: F401  (to be inherited)


def preload_solver(argv: list[str]) -> None:
    """Build the run's solver once: numba imported, the kernels loaded (or compiled)."""
    from platoon.config import load_config
    from platoon.control.registry import build

    a = _parser().parse_args(argv)
    cfg = load_config(a.config, a.overrides)
    if cfg.platoon.followers > 0:
        if not kernels_cached():
            log.info("compiling the solver's kernels (first run on this machine)")
        warm_up = getattr(build(cfg, "f1"), "warm_up", None)
        if callable(warm_up):  # the hybrid MPC's, or whatever a user's controller builds
            warm_up()


def _redirect(log: str, append: bool) -> None:
    """Stdout and stderr to ``log``, stdin from /dev/null (as the launcher's spawn does)."""
    flags = os.O_WRONLY | os.O_CREAT | (os.O_APPEND if append else os.O_TRUNC)
    fd = os.open(log, flags, 0o644)
    null = os.open(os.devnull, os.O_RDONLY)
    os.dup2(null, 0)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)
    os.close(null)


def _become(request: dict[str, Any], parent: int) -> None:
    """In the forked node: wait to be the launcher's, look like the node, run it; never returns."""
    code = 1
    try:
        deadline = time.monotonic() + REPARENT_TIMEOUT
        while os.getppid() == parent and time.monotonic() < deadline:
            time.sleep(0.0005)
        os.setsid()
        args = [str(a) for a in request["args"]]
        # The title before the environment: setproctitle writes over the memory of both.
        setproctitle.setproctitle(" ".join([sys.executable, "-m", "agents", *args]))
        _redirect(request["log"], bool(request.get("append")))
        if isinstance(request.get("env"), dict):  # the run's, made after this server started
            os.environ.clear()
            os.environ.update({str(k): str(v) for k, v in request["env"].items()})
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGPIPE):
            signal.signal(sig, signal.SIG_DFL)
        code = node_main(args)
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
    except BaseException:  # a bug: its traceback in the node's log, exit 1 as a spawned node
        import traceback

        traceback.print_exc()
    finally:
        try:
            sys.stdout.flush()
            sys.stderr.flush()
        finally:
            os._exit(code)


def fork_node(request: dict[str, Any]) -> int:
    """Fork the node of ``request`` twice over, so that it is reparented; returns its PID."""
    sys.stdout.flush()
    sys.stderr.flush()
    r, w = os.pipe()
    middle = os.fork()
    if middle == 0:  # the intermediate: forks the node, says its PID, exits at once
        try:
            os.close(r)
            me = os.getpid()
            node = os.fork()
            if node == 0:
                os.close(w)
                _become(request, me)
            os.write(w, f"{node}\n".encode())
        finally:
            os._exit(0)
    os.close(w)
    with os.fdopen(r, "rb") as pipe:
        answer = pipe.read()
    os.waitpid(middle, 0)
    return int(answer)


def main(argv: list[str] | None = None) -> int:
    """``python -m agents.zygote ARGS``: the fork server, for the launcher."""
    argv = sys.argv[1:] if argv is None else argv
    die_with_launcher()
    setup_logging(_parser().parse_args(argv).log_level)
    return serve(argv)


def _parser() -> argparse.ArgumentParser:
    """The fork server's command line: the run and its config, as its nodes get them."""
    ap = argparse.ArgumentParser(prog="python -m agents.zygote", description="The run's fork server.")
    ap.add_argument("--run", required=True, help="run id")
    ap.add_argument("--config", default=None, help="TOML config (default configs/paper.toml)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], help="section.key=value")
    ap.add_argument("--log-level", default="INFO", choices=LOG_LEVELS, help="logging threshold")
    return ap


def serve(argv: list[str]) -> int:
    """Preload, say ready, then answer a request per line until stdin closes; returns 0.

    Two stages, so that the nodes without a solver start while the solver's kernels load: first
    the nodes' modules (``{"ready": "nodes"}``), then, on ``{"preload": "solver"}``, the run's
    solver (``{"ready": true}``).  Any other request is a node to fork (``{"pid": N}``).
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the launcher's Ctrl-C is for the nodes
    out = sys.stdout
    sys.stdout = sys.stderr  # nothing but answers on the launcher's pipe

    def say(answer: dict[str, Any]) -> None:
        out.write(json.dumps(answer) + "\n")
        out.flush()

    preload_nodes()
    _freeze()
    say({"ready": "nodes"})
    for line in sys.stdin:
        try:
            request = json.loads(line)
            if request.get("preload") == "solver":
                preload_solver(argv)
                _freeze()
                say({"ready": True})
                continue
            say({"pid": fork_node(request)})
        except (OSError, ValueError, KeyError, TypeError) as exc:
            say({"error": f"{type(exc).__name__}: {exc}"})
    return 0


def _freeze() -> None:
    """What the nodes inherit, out of the collector's way.

    A collection in a node then walks none of it (nor writes to its pages, which stay shared).
    """
    gc.collect()
    gc.freeze()


if __name__ == "__main__":
    sys.exit(main())
