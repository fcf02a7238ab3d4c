"""The exceptions platoon raises on purpose, and the exit code each one means.

Every error a user can cause is one of these, phrased as one line; the CLI and the node entry
point print it and exit with :attr:`PlatoonError.exit_code`.  Anything else that escapes is a
bug: a crash (exit 1, with its traceback in the log), never "bad usage".

========================  =========  ==========================================================
class                     exit code  meaning
========================  =========  ==========================================================
:class:`ConfigError`      2          a config file, key or value is wrong
:class:`RecordingError`   2          a file is not a readable MCAP recording
:class:`UsageError`       2          a command's arguments are wrong (an unknown robot, run id)
:class:`NodeError`        1          a node or a run failed while running
:class:`ControllerError`  1          a follower's controller raised, or answered wrong
========================  =========  ==========================================================
"""

from __future__ import annotations

__all__ = [
    "PlatoonError", "ConfigError", "RecordingError", "UsageError", "NodeError", "ControllerError", "Stalled",
]  # fmt: skip


class PlatoonError(Exception):
    """Base of platoon's own errors; ``exit_code`` is what the command line exits with."""

    exit_code = 1


class ConfigError(PlatoonError, ValueError):
    """A configuration problem, phrased as one line for the user."""

    exit_code = 2


class RecordingError(PlatoonError, ValueError):
    """A file that is not a readable MCAP recording (missing, empty, not MCAP)."""

    exit_code = 2


class UsageError(PlatoonError, ValueError):
    """Bad arguments to a command or a node (an unknown ``--robot``, a bad run id)."""

    exit_code = 2


class NodeError(PlatoonError):
    """A node, or the run it belongs to, failed while running."""

    exit_code = 1


class ControllerError(NodeError):
    """A follower's controller raised, answered what is not a good decision, or never returned.

    Its one line names the robot, the tick and what was wrong (:mod:`platoon.control.checks`);
    ``robot`` and ``tick`` say them apart.
    """

    def __init__(self, message: str, robot: str = "", tick: int = -1) -> None:
        super().__init__(message)
        self.robot, self.tick = robot, tick


class Stalled(BaseException):
    """A call that did not return in its time, raised inside it.

    The time is a controller's ``controller.step_timeout`` or a node's ``run.stall_timeout``.  A
    BaseException, as KeyboardInterrupt is: the stalled code's own ``except Exception`` does
    not swallow it.  Its text says which limit it was.
    """


class RunOver(PlatoonError):
    """A node joined a run that has already ended (a late restart): nothing to do, exit 0."""

    exit_code = 0
