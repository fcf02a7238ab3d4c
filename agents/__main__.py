"""``python -m agents KIND --run ID --config FILE [--robot NAME] --connect ENDPOINT [--set k=v]``.

The light entry point the launcher spawns (``platoon node`` takes the same arguments).  Exit
codes: 0 done, 1 the node failed (a crash: its traceback is in the log), 2 bad usage or config
(one line on stderr), 130 interrupted.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys

from agents.nodes import KINDS

LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")
#: Environment variable in which the launcher passes its PID to the nodes it starts.
LAUNCHER_PID = "PLATOON_LAUNCHER_PID"
#: Where the launcher tells its nodes their credentials are (a folder path, never a password).
AUTH_ENV = "PLATOON_AUTH"
log = logging.getLogger("agents")


def parser() -> argparse.ArgumentParser:
    """The node's command line."""
    ap = argparse.ArgumentParser(prog="python -m agents", description="Start one platoon node.")
    ap.add_argument("kind", choices=KINDS)
    ap.add_argument("--run", required=True, help="run id (keys live under platoon/<run>/)")
    ap.add_argument("--config", default=None, help="TOML config (default configs/paper.toml)")
    ap.add_argument("--robot", default=None, help="follower name, for a controller (f1, f2, ...)")
    ap.add_argument("--connect", required=True, help="Zenoh router endpoint, e.g. tcp/127.0.0.1:7447")
    ap.add_argument("--set", dest="overrides", action="append", default=[], help="section.key=value")
    ap.add_argument("--record", default=None, help="recorder: output path (default recordings/<run>.mcap)")
    ap.add_argument(
        "--summary",
        action="store_true",
        help="recorder: write the run's summary as it ends (<run>.logs/summary.json)",
    )
    ap.add_argument("--foxglove", default="127.0.0.1:8765", help="viewer: HOST:PORT of its WebSocket server")
    ap.add_argument("--join", action="store_true", help="join a run under way (a restarted node)")
    ap.add_argument("--log-level", default="INFO", choices=LOG_LEVELS, help="logging threshold")
    ap.add_argument(
        "--auth", default=None, help=f"credentials file or the run's auth folder (else ${AUTH_ENV}, if set)"
    )
    ap.add_argument(
        "--tls-dir", default=None, help="for a tls/ endpoint: a folder with ca.pem, cert.pem, key.pem"
    )
    return ap


def setup_logging(level: str = "INFO") -> None:
    """Log lines to stderr (the launcher sends a node's stderr to ``<run>.logs/<node>.log``)."""
    logging.basicConfig(
        stream=sys.stderr, level=level, format="%(asctime)s %(name)s %(levelname)s: %(message)s"
    )


def die_with_launcher() -> None:
    """End this node when the launcher that started it dies (Linux).

    The launcher ends its nodes itself; this covers a launcher killed hard (SIGKILL), whose
    router goes with it: its nodes would otherwise wait on a dead bus for ever.
    """
    launcher = os.environ.get(LAUNCHER_PID)
    if not launcher or not sys.platform.startswith("linux"):
        return
    import ctypes

    pr_set_pdeathsig = 1
    ctypes.CDLL(None).prctl(pr_set_pdeathsig, signal.SIGTERM)
    if os.getppid() != int(launcher):  # it died before we asked
        sys.exit(1)


def command_line(
    kind: str, run: str, config: str | None, robot: str | None, connect: str, overrides: list[str]
) -> str:
    """The node's command line as ``python -m agents`` takes it (what the recording names)."""
    import shlex

    args = ["python", "-m", "agents", kind, "--run", run]
    args += ["--robot", robot] if robot else []
    args += ["--config", config] if config else []
    for o in overrides:
        args += ["--set", o]
    return shlex.join([*args, "--connect", connect])


def run_node(
    kind: str,
    run: str,
    config: str | None,
    robot: str | None,
    connect: str,
    overrides: list[str],
    record: str | None = None,
    join: bool = False,
    foxglove: str = "127.0.0.1:8765",
    auth: str | None = None,
    tls_dir: str | None = None,
    summarize: bool = False,
) -> int:
    """Load the config and run one node until the world says done; returns an exit code."""
    from agents.common import NodeContext
    from platoon.config import load_config
    from platoon.errors import PlatoonError, UsageError
    from platoon.io.messages import Keys
    from platoon.runtime.paths import RunPaths

    try:
        cfg = load_config(config, overrides)
        Keys(run)
        # Credentials come from a file path (the launcher's in the environment), never a password
        # on the command line, where ps would show it.  With neither --config nor --set the node
        # takes the run's config from the run itself.
        ctx = NodeContext(
            cfg,
            run,
            connect,
            robot,
            joining=join,
            auth=auth or os.environ.get(AUTH_ENV) or None,
            tls_dir=tls_dir,
            adopt=config is None and not overrides,
            command=command_line(kind, run, config, robot, connect, overrides),
            record=RunPaths.of(run, record).recording if kind == "recorder" else None,
            foxglove=foxglove,
            summarize=summarize and kind == "recorder",
        )
        if kind == "controller" and not ctx.adopt:
            ctx.check_robots()  # before connecting: a wrong --robot is bad usage, whatever the router does
            from agents.common import robots_of
            from platoon.control.registry import resolve

            for mine in robots_of(robot):  # a kind this host cannot import: one line, exit 2
                resolve(cfg.for_robot(mine).controller.kind)
        if kind == "viewer":
            from platoon.io.transport import parse_address

            try:
                parse_address(foxglove)
            except ValueError as exc:
                raise UsageError(f"--foxglove: {exc}") from None
    except PlatoonError as exc:
        print(f"error: {kind}: {exc}", file=sys.stderr)
        return exc.exit_code
    log.info("%s node of run %s on %s", kind, run, connect)
    if any(f.kind in ("exit1", "exit0") for f in cfg.faults):
        # The scenario's exit faults (the launcher sends these at their tick): an abrupt exit.
        signal.signal(signal.SIGUSR1, lambda *a: os._exit(1))
        signal.signal(signal.SIGUSR2, lambda *a: os._exit(0))
    from agents.common import nice, on_sigterm
    from agents.nodes import NICE, serve

    nice(NICE.get(kind, 0))
    on_sigterm(kind)
    return serve(kind, ctx)


def main(argv: list[str] | None = None) -> int:
    """``python -m agents``."""
    a = parser().parse_args(argv)
    die_with_launcher()
    setup_logging(a.log_level)
    return run_node(
        a.kind,
        a.run,
        a.config,
        a.robot,
        a.connect,
        a.overrides,
        a.record,
        a.join,
        a.foxglove,
        a.auth,
        a.tls_dir,
        a.summary,
    )


if __name__ == "__main__":
    sys.exit(main())
