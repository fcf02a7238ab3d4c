"""Every kind of node, and how one is served until its run ends: the same under both engines.

:func:`serve` runs ``agents.<kind>.main(ctx)`` and turns how it ended into an exit code: 0 done,
1 a crash (its traceback logged), 2 bad usage or config (one line on stderr), 130 interrupted.
The processes engine calls it in each node's process (``python -m agents KIND``), the one-process
engine in each node's task, with the context's bus the engine's.
"""

from __future__ import annotations

import importlib
import logging
import sys

from agents.common import NodeContext
from platoon.errors import PlatoonError

__all__ = ["KINDS", "NICE", "serve"]

KINDS = ("world", "camera", "radio", "controller", "leader", "recorder", "viewer", "ros2")
#: How much a node's own process yields the cores to the others (os.nice): the world and the
#: camera are short steps every controller waits on; the recorder is off the critical path.
NICE = {"controller": 3, "recorder": 10, "ros2": 10}

log = logging.getLogger("agents")


def serve(kind: str, ctx: NodeContext) -> int:
    """Run the node ``kind`` on ``ctx`` until its run ends; returns its exit code."""
    try:
        module = importlib.import_module(f"agents.{kind}")
        code: int = module.main(ctx)
        log.info("%s node done (exit %d)", kind, code)
        return code
    except KeyboardInterrupt:
        log.info("%s node interrupted", kind)
        return 130
    except PlatoonError as exc:
        if exc.exit_code == 0:  # nothing wrong (a restarted node that came after the end)
            log.info("%s node: %s", kind, exc)
            return 0
        print(f"error: {kind}: {exc}", file=sys.stderr)
        return exc.exit_code
    except Exception:
        # A bug, not bad usage: the traceback goes to the node's log and the engine sees exit 1.
        log.exception("%s node crashed", kind)
        return 1
