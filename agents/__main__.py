"""``python -m agents KIND --run ID --config FILE [--robot NAME] --connect ENDPOINT [--set k=v]``.

The light entry point the launcher spawns (``platoon node`` takes the same arguments).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

KINDS = ("world", "camera", "controller", "leader", "recorder")


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m agents", description="Start one platoon node.")
    ap.add_argument("kind", choices=KINDS)
    ap.add_argument("--run", required=True, help="run id (keys live under platoon/<run>/)")
    ap.add_argument("--config", default=None, help="TOML config (default configs/paper.toml)")
    ap.add_argument("--robot", default=None, help="follower name, for a controller (f1, f2, ...)")
    ap.add_argument("--connect", required=True, help="Zenoh router endpoint, e.g. tcp/127.0.0.1:7447")
    ap.add_argument("--set", dest="overrides", action="append", default=[], help="section.key=value")
    ap.add_argument("--record", default=None, help="recorder: output path (default recordings/<run>.mcap)")
    ap.add_argument("--join", action="store_true", help="join a run under way (a restarted node)")
    return ap


def run_node(kind: str, run: str, config: str | None, robot: str | None, connect: str,
             overrides: list[str], record: str | None = None, join: bool = False) -> int:
    """Load the config and run one node until the world says done; returns an exit code."""
    from agents.common import NodeContext
    from platoon.config import ConfigError, load_config
    from platoon.messages import Keys

    try:
        cfg = load_config(config, overrides)
        Keys(run)
    except (ConfigError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    ctx = NodeContext(cfg, run, connect, robot, joining=join)
    try:
        if kind == "recorder":
            from agents import recorder

            return recorder.main(ctx, Path(record) if record else Path("recordings") / f"{run}.mcap")
        module = __import__(f"agents.{kind}", fromlist=["main"])
        return module.main(ctx)
    except KeyboardInterrupt:
        return 130
    except ValueError as exc:
        print(f"error: {kind}: {exc}", file=sys.stderr)
        return 2


def main(argv: list[str] | None = None) -> int:
    a = parser().parse_args(argv)
    return run_node(a.kind, a.run, a.config, a.robot, a.connect, a.overrides, a.record, a.join)


if __name__ == "__main__":
    sys.exit(main())
