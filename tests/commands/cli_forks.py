"""A fork server for tests that run the command line many times: ``python tests/commands/cli_forks.py``.

It imports the command line once, then for each request (a JSON line on stdin: ``argv``, ``cwd``,
``out``, ``err``) forks a child that is a process of its own (its own session, its title the
command it runs, its stdout and stderr in the files named), which runs the real console entry
point, ``platoon.commands.cli:main``, with that argv.  It answers each request with the child's
exit code (``{"code": N}``), after at most 60 s (the child's session killed then: ``-9``).  A
child is what ``python -m platoon.commands.cli ARGV`` would be, without the second of imports.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import time
import traceback

import setproctitle

import platoon.commands.cli as cli


def _child(req: dict) -> None:
    os.setsid()
    os.chdir(req["cwd"])
    for fd, path in ((1, req["out"]), (2, req["err"])):
        target = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(target, fd)
        os.close(target)
    setproctitle.setproctitle(" ".join(["platoon", *req["argv"]]))
    sys.argv = ["platoon", *req["argv"]]
    code = 0
    try:
        cli.main()
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    except BaseException:  # noqa: BLE001 - what a crash would print
        traceback.print_exc()
        code = 1
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def main() -> None:
    for line in sys.stdin:
        req = json.loads(line)
        pid = os.fork()
        if pid == 0:
            _child(req)
        deadline = time.monotonic() + 60
        while True:
            done, status = os.waitpid(pid, os.WNOHANG)
            if done:
                code = os.waitstatus_to_exitcode(status)
                break
            if time.monotonic() > deadline:
                os.killpg(pid, signal.SIGKILL)
                os.waitpid(pid, 0)
                code = -9
                break
            time.sleep(0.005)
        print(json.dumps({"code": code}), flush=True)


if __name__ == "__main__":
    main()
