"""Sweeps on the one-process engine: points run in worker processes that import and compile once.

:func:`run_point` runs one point in the calling process (a worker of :class:`LocalPool`, or a
Dask worker) on :class:`agents.local.LocalEngine` and returns its row, which is the processes
engine's row of the same point (:func:`platoon.studies.sweep.execute`) but for ``wall_s``,
``speed``, ``log``, ``recording`` and ``engine``.  Each point is a fresh engine: nothing of one
point reaches the next (a point run after others gives the same bytes as alone).

:class:`LocalPool` keeps ``jobs`` workers busy.  A point still going after ``timeout`` is ended
by the engine (status 124); a worker that dies (a crash, a kill, a node stuck where nothing
reaches it) gives its point a row with the exit status and is replaced; a stop (Ctrl-C) ends the
points under way, whose rows are not kept.
"""

from __future__ import annotations

import json
import math
import multiprocessing
import os
import signal
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing.connection import Connection, wait
from pathlib import Path
from typing import Any

from agents.local import LocalEngine
from platoon.analysis.metrics import summary
from platoon.config import load_config
from platoon.control.registry import check_plugins
from platoon.errors import PlatoonError
from platoon.io.messages import json_safe
from platoon.runtime.paths import RunPaths
from platoon.runtime.supervisor import outcome
from platoon.studies.sweep import Point, row_of

__all__ = ["LocalPool", "run_point"]

#: Seconds beyond a point's timeout before its worker is killed (the engine ends it on time
#: unless a node is stuck where nothing reaches it).
GRACE = 15.0


def run_point(
    point: Point, workdir: str, keep: str | None = None, remote: bool = False, timeout: float = 3600.0
) -> dict[str, Any]:
    """Run one point in this process on the one-process engine and return its CSV row.

    The row is :func:`execute`'s for the same point (the same run, the same figures) but for
    ``wall_s``, ``speed``, ``log``, ``recording`` and ``engine``.  Without ``keep`` the run
    writes no file (its summary comes from what it holds), with it its recording goes to
    ``keep``; its log (``<run>.logs/local.log``) goes to ``workdir``/runs, as a processes run's.
    """
    t0 = time.monotonic()
    rec = RunPaths.of(point.run_id, folder=Path(keep)).recording if keep else None
    logs = RunPaths.of(point.run_id, folder=Path(workdir) / "runs").logs
    data: dict[str, Any] | None = None
    try:
        cfg = load_config(point.config, point.overrides)
        check_plugins(cfg)
        engine = LocalEngine(cfg, run_id=point.run_id, record=rec or False, timeout=timeout, logs=logs)
        res = engine.run()
        status, line = outcome(cfg, res)
        if res.timed_out:
            line = f"no result within --run-timeout {timeout:g} s"
        if res.done is not None and res.ticks and not res.missing and res.kept is not None:
            # Through JSON, as a run's --json comes to execute(): the same numbers, NaN as None.
            data = json.loads(json.dumps(json_safe(res.figures(cfg, summary(res.kept)))))
    except PlatoonError as exc:
        status, line = exc.exit_code, str(exc)
    host = socket.gethostname()
    where = (lambda p: f"{host}:{p}") if remote else str
    row = row_of(point, status, time.monotonic() - t0, data)
    row["engine"] = "local"
    row["log"] = where(logs)
    row["recording"] = where(rec) if rec is not None and rec.exists() else ""
    if status != 0 and line:
        row["error"] = line.splitlines()[-1][:300]
    return row


def _serve(conn: Connection, workdir: str) -> None:
    """A worker: run the points it is sent, one at a time, until it is sent None.

    Its process title names the sweep's folder, as the command lines of a processes run do.
    """
    import setproctitle

    setproctitle.setproctitle(f"platoon sweep worker {workdir}")
    while True:
        try:
            job = conn.recv()
        except (EOFError, KeyboardInterrupt):
            return
        if job is None:
            return
        point, workdir, keep, timeout = job
        try:
            row = run_point(point, workdir, keep, False, timeout)
        except KeyboardInterrupt:
            return
        except Exception as exc:  # noqa: BLE001 - a bug of one point is that point's row
            row = row_of(point, 1, math.nan, None)
            row.update(engine="local", recording="", error=f"{type(exc).__name__}: {exc}"[:300])
            row["log"] = str(RunPaths.of(point.run_id, folder=Path(workdir) / "runs").logs)
        try:
            conn.send(row)
        except OSError:  # the sweep stopped and hung up: this point's row is nobody's
            return


@dataclass
class _Worker:
    proc: Any
    conn: Connection
    point: Point | None = None
    started: float = 0.0


class LocalPool:
    """``jobs`` worker processes running points on the one-process engine (see the module docstring)."""

    def __init__(self, jobs: int, workdir: str, keep: str | None, timeout: float) -> None:
        self.jobs, self.workdir, self.keep, self.timeout = jobs, workdir, keep, timeout
        self._ctx = multiprocessing.get_context("spawn")  # a fresh interpreter: no thread of ours
        self.workers: list[_Worker] = []

    def _start(self) -> _Worker:
        mine, theirs = self._ctx.Pipe()
        proc = self._ctx.Process(target=_serve, args=(theirs, self.workdir), daemon=True)
        proc.start()
        theirs.close()
        worker = _Worker(proc, mine)
        self.workers.append(worker)
        return worker

    def run(self, points: list[Point], finish: Callable[[Point, dict[str, Any]], None]) -> None:
        """Run every point, ``finish(point, row)`` as each ends; a stop (KeyboardInterrupt) goes up."""
        queue = list(points)
        try:
            for _ in range(min(self.jobs, len(queue))):
                self._start()
            while queue or any(w.point is not None for w in self.workers):
                for w in self.workers:
                    if w.point is None and queue:
                        w.point, w.started = queue.pop(0), time.monotonic()
                        w.conn.send((w.point, self.workdir, self.keep, self.timeout))
                self._collect(finish)
        except BaseException:
            self._end(signal.SIGINT)
            raise
        self._end(None)

    def _collect(self, finish: Callable[[Point, dict[str, Any]], None]) -> None:
        """Wait for a row, a worker's death or a point past its time; act on what came."""
        busy = [w for w in self.workers if w.point is not None]
        ready = wait([w.conn for w in busy] + [w.proc.sentinel for w in busy], timeout=0.5)
        for w in busy:
            assert w.point is not None
            if w.conn in ready:
                try:
                    row = w.conn.recv()
                except EOFError:
                    row = None
                if row is not None:
                    point, w.point = w.point, None
                    finish(point, row)
                    continue
            late = time.monotonic() - w.started > self.timeout + GRACE
            if w.proc.sentinel in ready or not w.proc.is_alive() or late:
                self._replace(w, finish, late)

    def _replace(self, w: _Worker, finish: Callable[[Point, dict[str, Any]], None], late: bool) -> None:
        """A worker that died, or is stuck past its point's time: its point's row, a new worker."""
        assert w.point is not None
        if w.proc.is_alive():
            w.proc.kill()
        w.proc.join()
        code = 124 if late else (w.proc.exitcode if w.proc.exitcode is not None else 1)
        row = row_of(w.point, code, time.monotonic() - w.started, None)
        why = f"no result within {self.timeout:g} s" if late else f"its worker died (exit {w.proc.exitcode})"
        row.update(engine="local", recording="", error=why)
        row["log"] = str(RunPaths.of(w.point.run_id, folder=Path(self.workdir) / "runs").logs)
        self.workers.remove(w)
        w.conn.close()
        finish(w.point, row)
        self._start()

    def _end(self, sig: int | None) -> None:
        """End every worker: told to stop (None), or signalled (a stop: their points end too).

        On a stop the pipes close too: a worker whose point ended on the signal, or that was
        waiting for one, reads the end of its pipe and returns at once.
        """
        for w in self.workers:
            try:
                if sig is None:
                    w.conn.send(None)
                elif w.proc.is_alive() and w.proc.pid is not None:
                    os.kill(w.proc.pid, sig)
                    w.conn.close()
            except (OSError, ValueError):
                pass
        deadline = time.monotonic() + 10.0
        for w in self.workers:
            w.proc.join(max(0.1, deadline - time.monotonic()))
            if w.proc.is_alive():
                w.proc.kill()
                w.proc.join()
            w.conn.close()
        self.workers = []
