"""``platoon check-controller``: a controller called on synthetic observations, before any run.

As Gymnasium's env checker calls an environment: what a run would find mid-run (an exception, a
wheel speed that is not finite, a plan of the wrong shape, ``d_des <= 0``, a ``decide`` past
``controller.step_timeout``) is found here first, by the checks every run makes on each decision
(:mod:`platoon.control.checks`).
"""

from __future__ import annotations

import time
from pathlib import Path

import typer
from rich.table import Table

from agents.common import step_timer
from platoon.commands.common import app, console, fail
from platoon.config import load_config
from platoon.control.checks import decide_checked, filled_fields, synthetic
from platoon.control.registry import build
from platoon.errors import ConfigError, ControllerError, PlatoonError


@app.command("check-controller")
def check_controller(
    kind: str = typer.Argument(
        ..., help='A controller kind: "hybrid_mpc", a registered name, "module:Class".'
    ),
    config: Path | None = typer.Option(None, "--config", help="TOML config (default configs/paper.toml)."),
    set_: list[str] = typer.Option([], "--set", help="Override a config key: section.key=value."),
    robot: str | None = typer.Option(None, "--robot", help="The follower it drives (default the last)."),
) -> None:
    """Call a controller on synthetic observations of a config; exit 1 if any answer is wrong."""
    try:
        cfg = load_config(config, [*set_, f'controller.kind="{kind}"'])
    except ConfigError as exc:
        fail(str(exc))
    me = robot or f"f{cfg.platoon.followers}"
    if me not in [f"f{k}" for k in range(1, cfg.platoon.followers + 1)]:
        fail(f"--robot: {me!r} is not a follower of this config (f1 .. f{cfg.platoon.followers})")
    mine = cfg.for_robot(me)
    try:
        ctrl = build(cfg, me)
    except PlatoonError as exc:
        fail(str(exc), code=exc.exit_code)
    except Exception as exc:  # noqa: BLE001 - a user's constructor
        fail(f"{kind}: building {me}'s controller raised {type(exc).__name__}: {exc}", code=1)
    table = Table(title=f"{kind} as {me} ({mine.controller.step_timeout:g} s a decide at most)")
    for col in ("observation", "answer", "ms"):
        table.add_column(col, justify="right" if col == "ms" else "left")
    wrong, cases, timer = 0, synthetic(cfg, me), step_timer()
    for what, obs in cases:
        t0 = time.perf_counter()
        try:
            with timer(mine.controller.step_timeout):
                d = decide_checked(ctrl, obs, mine.mpc.horizon)
            said = f"ok: omega ({d.omega[0]:.3f}, {d.omega[1]:.3f}) rad/s, d_des {float(d.d_des):.3f} m"
        except ControllerError as exc:
            wrong += 1
            said = f"[red]{str(exc).split(': ', 1)[-1]}[/red]"
        table.add_row(what, said, f"{(time.perf_counter() - t0) * 1e3:.1f}")
    console.print(table)
    console.print(f"what {me}'s observations hold in this config:", highlight=False)
    for line in filled_fields(cfg, me):
        console.print(f"  {line}", highlight=False, markup=False)
    if wrong:
        console.print(f"{wrong} of {len(cases)} answers wrong: a run would stop there")
        raise typer.Exit(1)
