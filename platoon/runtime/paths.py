"""Where a run's files go: its recording, and beside it its logs, credentials and figures.

One definition, used by the command line, the launcher, the nodes and the sweep: a run's
recording is ``recordings/<run>.mcap`` unless ``--record`` says otherwise, and every other file
of the run is named after the recording's stem, next to it.
"""

from __future__ import annotations

import secrets
import time
from dataclasses import dataclass
from pathlib import Path

__all__ = ["RECORDINGS", "RunPaths", "new_run_id"]

#: The folder of recordings, relative to where a run is started.
RECORDINGS = Path("recordings")


@dataclass(frozen=True)
class RunPaths:
    """The files of one run, all derived from its recording's path.

    Parameters
    ----------
    recording : Path
        The run's MCAP file.
    """

    recording: Path

    @classmethod
    def of(cls, run: str, record: Path | str | None = None, folder: Path | None = None) -> RunPaths:
        """The paths of run ``run``: ``record`` if given, else ``<folder>/<run>.mcap``.

        ``folder`` defaults to :data:`RECORDINGS`.
        """
        if record is not None:
            return cls(Path(record))
        return cls((RECORDINGS if folder is None else folder) / f"{run}.mcap")

    def beside(self, suffix: str) -> Path:
        """A file or folder next to the recording, named by its stem and ``suffix``."""
        return self.recording.parent / f"{self.recording.stem}{suffix}"

    @property
    def logs(self) -> Path:
        """The folder of the nodes' and the launcher's logs, ``<stem>.logs/``."""
        return self.beside(".logs")

    @property
    def summary(self) -> Path:
        """The run's summary as its recorder held it, ``<stem>.logs/summary.json`` (the command's table)."""
        return self.logs / "summary.json"

    @property
    def auth(self) -> Path:
        """The folder of the run's credentials, ``<stem>.auth/`` (one file per node; gone when it ends)."""
        return self.beside(".auth")

    @property
    def metrics(self) -> Path:
        """The run's figures as ``platoon run --json`` writes them for a sweep, ``<stem>.json``."""
        return self.beside(".json")


def new_run_id() -> str:
    """A run id that sorts by time and never repeats."""
    return time.strftime("%Y%m%d-%H%M%S") + "-" + secrets.token_hex(3)
