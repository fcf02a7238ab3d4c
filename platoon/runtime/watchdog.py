"""The one-process engine's watchdog: a node whose call never returns is ended (see :class:`Watchdog`)."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from platoon.errors import Stalled
from platoon.runtime.local import Hub, Task

__all__ = ["NodeHung", "StepHung", "Watchdog"]


class NodeHung(Stalled):
    """Raised in a task whose call has not returned for the run's ``stall_timeout`` (the watchdog's).

    A BaseException, as KeyboardInterrupt is: a node's own ``except Exception`` does not swallow it.
    Its text is the limit it passed (``run.stall_timeout = 10 s``).
    """

    limit = "run.stall_timeout"

    def __str__(self) -> str:
        return self.limit


class StepHung(NodeHung):
    """Raised in a controller's task whose ``decide`` has not returned for ``controller.step_timeout``."""

    limit = "controller.step_timeout"


class Watchdog:
    """A thread that ends a task whose call never returns (nothing else can run meanwhile).

    When the hub's running task has not given control back for ``stall_timeout`` [s], it raises
    :class:`NodeHung` in that task (a pending exception of the hub's thread, and, on the main
    thread, a signal that interrupts a sleep), and the engine applies ``run.on_failure``.  If the
    task is still running ``grace`` [s] later (a call in C that has let go of the interpreter),
    ``abandon(name)`` is called from this thread: the engine finishes the recording and ends the
    process.  A call in C that never lets go of the interpreter stops this thread too: then
    ``faulthandler``'s own thread (no interpreter needed), re-armed here as long as this thread
    runs, writes every thread's stack to ``dump`` and ends the process with exit 1.

    A task's first call (its start-up: a controller built, a world made) has ``startup`` [s]
    (``run.startup_timeout``) if that is longer: a node process has as long to join its run, and
    its step timer starts with its first decide.
    """

    def __init__(
        self,
        hub: Hub,
        stall_timeout: float,
        abandon: Callable[[str], None],
        grace: float | None = None,
        dump: Any = None,
        steps: dict[str, float] | None = None,
        startup: float = 0.0,
    ) -> None:
        import sys
        import threading

        # The same patience again, 1 to 5 s: a call that ignored the exception will not return.
        grace = min(5.0, max(1.0, stall_timeout)) if grace is None else grace
        self.hub, self.stall_timeout, self.abandon, self.grace = hub, stall_timeout, abandon, grace
        #: controllers' tasks -> their ``controller.step_timeout`` [s] (as in a node process, whose
        #: own timer ends a decide past it, and whose run counts as stalled only later)
        self.steps = dict(steps or {})
        self.startup = startup
        self._hung: type[NodeHung] = NodeHung
        self.dump = dump if dump is not None else sys.stderr
        #: seconds after which faulthandler ends a process whose interpreter is held in C
        self.last_resort = max(stall_timeout, *(steps or {}).values()) + 2 * grace
        self.thread_id = threading.get_ident()
        self.main = threading.current_thread() is threading.main_thread()
        self.hung: Task | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._watch, name="platoon-watchdog", daemon=True)

    def __enter__(self) -> Watchdog:
        import signal

        if self.main:
            self._old = signal.signal(signal.SIGALRM, self._raise)
        self._arm()
        self._thread.start()
        return self

    def _arm(self) -> None:
        import faulthandler

        try:
            # From now: while this thread runs (a long start-up included) the deadline moves on.
            faulthandler.dump_traceback_later(self.last_resort, exit=True, file=self.dump)
        except (ValueError, OSError, AttributeError):  # no file descriptor to write to
            pass

    def __exit__(self, *exc: object) -> None:
        import faulthandler
        import signal

        self._stop.set()
        self._thread.join()
        faulthandler.cancel_dump_traceback_later()
        if self.main:
            signal.signal(signal.SIGALRM, self._old)

    def _raise(self, signum: int, frame: object) -> None:
        if self.hung is not None and self.hub.current is self.hung:
            raise self._hung(self.hung.name)

    def _watch(self) -> None:
        import ctypes
        import signal

        while not self._stop.wait(0.1):
            task, since = self.hub.current, self.hub.since
            limit = self.steps.get(task.name, self.stall_timeout) if task is not None else 0.0
            starting = task is not None and not task.started and self.startup > limit
            limit = self.startup if starting else limit
            if task is None or time.monotonic() - since < limit:
                self._arm()  # the run goes on: the last resort starts again
                continue
            self.hung = task
            if task.name in self.steps and not starting:  # a decide past its time: its own fault
                text = f"controller.step_timeout = {limit:g} s"
                self._hung = type("StepHung", (StepHung,), {"limit": text})
            else:
                key = "run.startup_timeout" if starting else "run.stall_timeout"
                self._hung = type("NodeHung", (NodeHung,), {"limit": f"{key} = {limit:g} s"})
            ctypes.pythonapi.PyThreadState_SetAsyncExc(
                ctypes.c_ulong(self.thread_id), ctypes.py_object(self._hung)
            )
            if self.main:
                signal.pthread_kill(self.thread_id, signal.SIGALRM)
            if self._stop.wait(self.grace):
                return
            if self.hub.current is task and self.hub.since == since:
                self.abandon(task.name)  # stuck where no exception reaches it
            self.hung = None
