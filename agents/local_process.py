"""The one-process engine's hold on the process it runs in: the run's log file, and the signals.

Kept apart from :mod:`agents.local`, the engine, which uses them for as long as a run runs.
"""

from __future__ import annotations

import logging
import signal
from pathlib import Path
from typing import Any

__all__ = ["LogTo", "RunLog", "Signals"]


class RunLog(logging.FileHandler):
    """The run's log file (the watchdog's last resort writes the threads' stacks there too)."""


class LogTo:
    """The nodes' and the engine's log lines into ``path`` (the node's name in each line)."""

    def __init__(self, path: Path, level: str) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.handler = RunLog(path)
        self.handler.setFormatter(logging.Formatter("%(asctime)s %(name)s %(levelname)s: %(message)s"))
        self.handler.setLevel(level)
        self.loggers = [logging.getLogger(n) for n in ("agents", "platoon")]
        self.level = level

    def __enter__(self) -> LogTo:
        self.old = [lg.level for lg in self.loggers]
        for lg in self.loggers:
            lg.addHandler(self.handler)
            lg.setLevel(self.level)
        return self

    def __exit__(self, *exc: object) -> None:
        for lg, level in zip(self.loggers, self.old):
            lg.removeHandler(self.handler)
            lg.setLevel(level)
        self.handler.close()


class Signals:
    """Ctrl-C and SIGTERM ask the run to stop, once; a second one is ignored (as on processes)."""

    def __init__(self, engine: Any) -> None:
        self.engine = engine

    def __enter__(self) -> Signals:
        self.old = {s: signal.signal(s, self._handle) for s in (signal.SIGINT, signal.SIGTERM)}
        return self

    def _handle(self, signum: int, frame: object) -> None:
        self.engine._interrupted = True

    def __exit__(self, *exc: object) -> None:
        for s, h in self.old.items():
            signal.signal(s, h)
