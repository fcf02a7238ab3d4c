"""``platoon sweep``: a parameter study over a grid and seeds, here or on a Dask cluster."""

from __future__ import annotations

import dataclasses
import math
import signal
import time
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from pathlib import Path
from typing import Any

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

from platoon.commands.common import app, check_folder, console, fail, interrupt, print_tables


def _is_spec(target: str | None) -> bool:
    if target is None:
        return False
    path = Path(target)
    if not path.is_file():
        return False
    import tomllib

    try:
        return "sweep" in tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError, UnicodeDecodeError):
        return False


@app.command()
def sweep(
    target: str | None = typer.Argument(
        None, help="A sweep spec (TOML with a [sweep] table) or a config the flags sweep (default paper)."
    ),
    grid: list[str] = typer.Option([], "--grid", help="A varied key: 'section.key=[JSON list]'. Repeatable."),
    seeds: str | None = typer.Option(
        None, "--seeds", help="Seeds: 0-9 or 0,3,5 [default: the spec's, or 0]."
    ),
    set_: list[str] = typer.Option(
        [], "--set", help="Override a config key for every run: section.key=value."
    ),
    followers: int | None = typer.Option(
        None, "--followers", "-k", help="Number of followers K of every run."
    ),
    horizon: int | None = typer.Option(None, "--horizon", "-N", help="MPC horizon N of every run."),
    duration: float | None = typer.Option(None, "--duration", help="Sim time of every run [s]."),
    jobs: int = typer.Option(
        1, "--jobs", "-j", min=1, help="Runs at once (workers of the local engine, or runs of processes)."
    ),
    out: Path = typer.Option(..., "--out", help="Folder of results.csv, summary.md, figures and logs."),
    metrics: str | None = typer.Option(
        None,
        "--metrics",
        help="Comma-separated metric columns for the summary [default: the spec's, or a few].",
    ),
    rank: str = typer.Option(
        "common_spacing_error_rms_m_mean",
        "--rank",
        help="Order the summary's points by this metric's mean, smallest first (\"\": the grid's order).",
    ),
    keep_recordings: bool = typer.Option(False, "--keep-recordings", help="Keep each run's MCAP recording."),
    recordings: Path | None = typer.Option(
        None,
        "--recordings",
        help="--keep-recordings: where (a folder Dask workers share) [default: OUT/recordings].",
    ),
    scheduler: str | None = typer.Option(
        None, "--scheduler", help="A Dask scheduler, tcp://HOST:PORT: its workers run the points."
    ),
    run_timeout: float = typer.Option(
        3600.0, "--run-timeout", min=0.001, help="A run not over after this [s] is ended: status 124."
    ),
    engine: str = typer.Option(
        "local",
        "--engine",
        help="local (each of --jobs workers runs points in one process, importing once) or processes "
        "(each point a platoon run of its own processes over Zenoh); the same rows.",
    ),
) -> None:
    """Run a grid of settings times seeds, one real platoon run each; a row per run in results.csv."""
    from platoon.studies import sweep as sw

    fixed = list(set_)
    for key, value in (
        ("platoon.followers", followers),
        ("mpc.horizon", horizon),
        ("sim.duration", duration),
    ):
        if value is not None:
            fixed.append(f"{key}={value}")
    spec, pts = _spec_and_points(target, grid, seeds, metrics, fixed)
    if rank and rank not in sw.known_metrics():
        fail(f"--rank: unknown metric {rank!r}; e.g. {', '.join(sw.DEFAULT_METRICS[1:3])}")
    if engine not in ("local", "processes"):
        fail(f'--engine: expected "local" or "processes", got {engine!r}')
    if engine == "local":
        _check_local_points(pts)
    if scheduler is not None and not scheduler.startswith("tcp://"):
        fail(f"--scheduler: expected tcp://HOST:PORT, got {scheduler!r}")
    check_folder("--out", out)
    if recordings is not None:
        if not keep_recordings:
            fail("--recordings goes with --keep-recordings")
        check_folder("--recordings", recordings)
    out.mkdir(parents=True, exist_ok=True)
    keep = str((recordings or out / "recordings").resolve()) if keep_recordings else None
    results = out / "results.csv"
    rows = sw.read_rows(results)
    wanted = {p.hash for p in pts}
    done = {r["hash"] for r in rows if r.get("status") == 0 and r.get("hash") in wanted}
    rows = [r for r in rows if not (r.get("status") != 0 and r.get("hash") in wanted)]  # failed: again
    todo = [p for p in pts if p.hash not in done]
    varied = spec.keys
    console.print(
        f"sweep: {len(pts)} runs ({len(pts) // len(spec.seeds)} points x {len(spec.seeds)} seeds), "
        f"{len(pts) - len(todo)} done before, {len(todo)} to run"
        + (f" on {scheduler}" if scheduler else f", {jobs} at a time"),
        soft_wrap=True,
    )
    t0 = time.monotonic()
    stopped = _run_stoppably(todo, out, keep, jobs, scheduler, rows, results, varied, run_timeout, engine)
    mine = [r for r in rows if r.get("hash") in wanted]
    shown = spec.metrics if not rank or rank in spec.metrics else [rank, *spec.metrics]
    summary = (
        sw.ranked(sw.summarise(mine, varied, shown), rank) if rank else sw.summarise(mine, varied, shown)
    )
    _report(out, summary, varied, shown, redraw=bool(todo))
    console.print(f"results: {results} ({len(mine)} rows, {time.monotonic() - t0:.1f} s)", soft_wrap=True)
    if stopped:
        console.print(f"stopped: {len(mine)} of {len(pts)} runs have a row", soft_wrap=True)
        raise typer.Exit(130)
    if any(r.get("status") != 0 for r in mine):
        raise typer.Exit(1)


def _spec_and_points(
    target: str | None, grid: list[str], seeds: str | None, metrics: str | None, fixed: list[str]
):
    """The sweep's spec (a spec file, or a config with ``--grid``) and its points; exit 2 if bad."""
    from platoon.config import ConfigError
    from platoon.studies import sweep as sw

    try:
        if _is_spec(target):
            assert target is not None
            spec = sw.read_spec(Path(target))
            extra = sw.parse_grid(grid)
            twice = set(extra) & set(spec.keys)
            if twice:
                raise ConfigError(f"--grid {', '.join(sorted(twice))}: already varied by the spec")
            if seeds is not None:
                spec = dataclasses.replace(spec, seeds=sw.parse_seeds(seeds))
            spec = dataclasses.replace(spec, grid={**spec.grid, **extra})
        else:
            spec = sw.SweepSpec(config=target, grid=sw.parse_grid(grid), seeds=sw.parse_seeds(seeds or "0"))
        if metrics is not None:
            spec = dataclasses.replace(spec, metrics=[m.strip() for m in metrics.split(",") if m.strip()])
        pts = sw.points(spec, fixed)
    except ConfigError as exc:
        fail(str(exc))
    except ValueError as exc:
        fail(f"--seeds: {exc}")
    known = sw.known_metrics()
    bad = [m for m in spec.metrics if m not in known]
    if bad or not spec.metrics:
        fail(
            f"--metrics: unknown {', '.join(bad) or '(none given)'}; "
            f"columns are e.g. {', '.join(sw.DEFAULT_METRICS)}"
        )
    return spec, pts


def _check_local_points(pts) -> None:
    """Every point can run on the one-process engine (lockstep), or exit 2 naming it."""
    from agents.local import check_local
    from platoon.config import load_config
    from platoon.errors import PlatoonError

    for point in pts:
        try:
            check_local(load_config(point.config, point.overrides))
        except PlatoonError as exc:
            fail(f"point {point.label}: {exc} (or sweep with --engine processes)")


def _run_stoppably(todo, out, keep, jobs, scheduler, rows, results, varied, run_timeout, engine) -> bool:
    """Run the points ``todo``, the rows written whatever happens; whether the sweep was stopped.

    Ctrl-C and SIGTERM stop the sweep, even if it was started with them ignored (a shell's
    background job, or a parent that ignores SIGINT, passes that on).
    """
    from platoon.studies import sweep as sw

    previous_int = signal.signal(signal.SIGINT, signal.default_int_handler)
    previous = signal.signal(signal.SIGTERM, interrupt)
    stopped = False
    try:
        if todo:
            finished = _run_all(todo, out, keep, jobs, scheduler, rows, results, varied, run_timeout, engine)
            stopped = finished < len(todo)
    except KeyboardInterrupt:
        stopped = True
    finally:
        signal.signal(signal.SIGTERM, previous)
        signal.signal(signal.SIGINT, previous_int)
        sw.write_rows(results, rows, varied)
    return stopped


def _row(point, fut) -> dict[str, Any]:
    """The row a finished future holds; a run that raised is a failed row, not the sweep's end."""
    from platoon.studies import sweep as sw

    try:
        return fut.result()
    except Exception as exc:  # noqa: BLE001 - any error of one run is that run's row
        row = sw.row_of(point, 1, math.nan, None)
        row["error"] = f"{type(exc).__name__}: {exc}"[:300]
        return row


def _run_all(
    todo,
    out: Path,
    keep: str | None,
    jobs: int,
    scheduler: str | None,
    rows,
    results,
    varied,
    timeout,
    engine,
) -> int:
    """Run the points, appending each finished row (and rewriting results.csv); returns how many."""
    from platoon.studies import sweep as sw

    count = 0
    columns = [TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn()]
    with Progress(*columns, console=console, transient=True) as prog:
        task = prog.add_task("runs", total=len(todo))

        def finish(point: sw.Point, row: dict[str, Any]) -> None:
            nonlocal count
            count += 1
            rows.append(row)
            sw.write_rows(results, rows, varied)
            prog.advance(task)
            gap = row.get("min_gap_m_min", math.nan)
            console.print(
                f"{count}/{len(todo)} {point.run_id} {point.label} seed {point.seed}: "
                f"exit {row['status']}, {row['wall_s']:.1f} s"
                + (f", min gap {gap:.4f} m" if isinstance(gap, float) and math.isfinite(gap) else "")
                + (f" ({row['error']})" if row.get("error") else ""),
                soft_wrap=True,
                highlight=False,
            )

        if scheduler is not None:
            _on_dask(scheduler, todo, str(out.resolve()), keep, finish, timeout, engine)
            return count
        if engine == "local":
            from platoon.studies.pool import LocalPool

            LocalPool(jobs, str(out), keep, timeout).run(todo, finish)
            return count
        with ThreadPoolExecutor(max_workers=jobs) as pool:
            futures: dict[Future, Any] = {}
            queue = list(todo)
            try:
                while queue or futures:
                    while queue and len(futures) < jobs:
                        point = queue.pop(0)
                        futures[pool.submit(sw.execute, point, str(out), keep, False, timeout)] = point
                    ready, _ = wait(list(futures), return_when=FIRST_COMPLETED, timeout=0.5)
                    for fut in ready:
                        point = futures.pop(fut)
                        finish(point, _row(point, fut))
            except KeyboardInterrupt:
                # Stop the runs under way as Ctrl-C stops a run; their rows are not kept.
                sw.stop_all()
                for fut in futures:
                    fut.cancel()
                wait(list(futures))
                raise
    return count


def _on_dask(address: str, todo, workdir: str, keep: str | None, finish, timeout: float, engine: str) -> None:
    """Submit every point to the Dask scheduler at ``address``; ``finish`` each row as it comes.

    On the local engine each point runs in its worker's process (imported once per worker); on
    processes, as a ``platoon run`` subprocess of the worker.
    """
    try:
        from distributed import Client, as_completed
    except ImportError:
        fail("--scheduler needs dask.distributed: pip install 'platoon[cluster]'")
    from platoon.studies import sweep as sw
    from platoon.studies.pool import run_point

    runner = run_point if engine == "local" else sw.execute
    try:
        client = Client(address, timeout=10)
    except OSError as exc:
        fail(f"--scheduler: cannot reach {address}: {exc}")
    try:
        futures = {
            client.submit(runner, p, workdir, keep, True, timeout, key=f"platoon-{p.run_id}", pure=False): p
            for p in todo
        }
        try:
            for fut in as_completed(futures):
                finish(futures[fut], _row(futures[fut], fut))
        except KeyboardInterrupt:
            client.cancel(list(futures))
            raise
    finally:
        client.close()


def _report(
    out: Path, summary: list[dict[str, Any]], varied: list[str], metrics: list[str], redraw: bool
) -> None:
    """The summary table (printed and summary.md) and, when rows changed, one figure per metric."""
    from platoon.studies.sweep import LEGEND

    def fmt(v: float) -> str:
        return "NaN" if not math.isfinite(v) else f"{v:.4g}"

    ranks = all("rank" in e for e in summary) and bool(summary)
    head = (["rank"] if ranks else []) + ["point", "n"] + [f"{m} mean ± std [min, max]" for m in metrics]
    table = []
    for entry in summary:
        label = ", ".join(f"{k}={v}" for k, v in entry["point"].items()) or "(base)"
        cells = [
            f"{fmt(s['mean'])} ± {fmt(s['std'])} [{fmt(s['min'])}, {fmt(s['max'])}]"
            for s in (entry[m] for m in metrics)
        ]
        table.append(([str(entry["rank"])] if ranks else []) + [label, str(entry["n"]), *cells])
    print_tables("sweep summary (successful runs; std with ddof = 1)", head, table)
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(r) + " |" for r in table]
    (out / "summary.md").write_text("# Sweep summary\n\n" + "\n".join(lines) + "\n\n" + LEGEND + "\n")
    if not redraw and (out / "figures").exists():
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    (out / "figures").mkdir(exist_ok=True)
    labels = [", ".join(f"{v}" for v in e["point"].values()) or "(base)" for e in summary]
    for m in metrics:
        fig, ax = plt.subplots(figsize=(max(5.0, 1.2 * len(summary) + 2), 3.8))
        xs = range(len(summary))
        mean = [e[m]["mean"] for e in summary]
        std = [e[m]["std"] if math.isfinite(e[m]["std"]) else 0.0 for e in summary]
        ax.errorbar(xs, mean, yerr=std, fmt="o", capsize=4, label="mean ± std")
        ax.plot(xs, [e[m]["min"] for e in summary], "v", c="0.5", ms=5, label="min")
        ax.plot(xs, [e[m]["max"] for e in summary], "^", c="0.5", ms=5, label="max")
        ax.set_xticks(list(xs), labels, rotation=20, ha="right", fontsize=8)
        ax.set_xlabel(", ".join(varied) or "(no varied key)")
        ax.set_ylabel(m)
        ax.set_title(f"{m} per grid point", fontsize=10)
        ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
        fig.tight_layout()
        fig.savefig(out / "figures" / f"{m}.png", dpi=110)
        plt.close(fig)
