"""Parameter studies: a grid of config values times seeds, one real ``platoon run`` per point.

A sweep is a list of :class:`Point` (a base config, overrides, a seed), every one checked by
loading its config before anything runs.  Each point runs as a ``platoon run`` subprocess (the
same code path as the command: separate processes over Zenoh, lockstep, its own router), which
writes its figures with ``--json``; :func:`row_of` turns them into one CSV row.  Rows are keyed by
a hash of the resolved config, the seed and the platoon version, so a sweep run again skips the
points it has.  :func:`execute` is what a local pool or a Dask worker calls.
"""

from __future__ import annotations

import csv
import hashlib
import itertools
import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from platoon.config import ConfigError, apply_overrides, config_hash, load_config
from platoon.control.registry import check_plugins
from platoon.runtime.paths import RunPaths
from platoon.runtime.processes import own_code
from platoon.shipped import platoon_version

__all__ = [
    "SweepSpec",
    "Point",
    "parse_seeds",
    "read_spec",
    "points",
    "execute",
    "row_of",
    "read_rows",
    "write_rows",
    "summarise",
    "FIXED_COLUMNS",
    "DEFAULT_METRICS",
    "LEGEND",
    "ranked",
]

#: The columns every results.csv starts with; grid keys, metrics, log and recording follow.
FIXED_COLUMNS = ["run_id", "seed", "status", "engine", "wall_s", "speed", "hash"]
#: Metrics the summary shows when ``--metrics`` does not say: the common yardstick's
#: (``common_*``, :data:`platoon.analysis.metrics.COMMON_METRICS`), so that kinds of controller
#: compare alike, the worst true gap and the string's growth.
DEFAULT_METRICS = [
    "min_gap_m_min",
    "common_spacing_error_rms_m_mean",
    "common_gap_std_m_mean",
    "common_path_rms_m_mean",
    "common_domega_rms_mean",
    "max_peak_ratio",
]
#: What a summary says of which metric measures what (summary.md's legend).
LEGEND = (
    "`common_*`: every follower against one yardstick, whatever its controller declares (the run's "
    "spacing policy d_safe + margin + eps + h·v with v the true speed, the leader's path, the "
    "gap's std, the wheel commands' steps). `rms_tracking_error_m`, `spacing_error_*`: against "
    "each controller's own declared d_des (not comparable across kinds)."
)
STABILITY = ["max_peak_ratio", "max_rms_ratio"]


@dataclass(frozen=True)
class SweepSpec:
    """What to sweep: a base config, grid and zip axes, seeds, overrides for every run."""

    config: str | None
    grid: dict[str, list[Any]] = field(default_factory=dict)
    zip: dict[str, list[Any]] = field(default_factory=dict)
    seeds: list[int] = field(default_factory=lambda: [0])
    set: list[str] = field(default_factory=list)
    metrics: list[str] = field(default_factory=lambda: list(DEFAULT_METRICS))

    @property
    def keys(self) -> list[str]:
        """The varied keys, grid first, then zip."""
        return [*self.grid, *self.zip]


@dataclass(frozen=True)
class Point:
    """One run of a sweep."""

    values: dict[str, Any]  # the varied keys' values
    seed: int
    overrides: list[str]  # everything, in order: the spec's set, flags, the values, the seed
    config: str | None
    hash: str

    @property
    def run_id(self) -> str:
        """The run id: from the hash, so a run again is the same run."""
        return f"sweep-{self.hash[:12]}"

    @property
    def label(self) -> str:
        """The varied values, as a reader would write them."""
        return ", ".join(f"{k}={json.dumps(v)}" for k, v in self.values.items()) or "(base)"


def parse_seeds(text: str | list[int]) -> list[int]:
    """``"0-9"``, ``"0,3,5"`` or a list of integers >= 0; ValueError otherwise."""
    if isinstance(text, list):
        seeds = text
    else:
        seeds = []
        for part in str(text).split(","):
            part = part.strip()
            if "-" in part:
                a, b = part.split("-", 1)
                if not (a.strip().isdigit() and b.strip().isdigit()) or int(b) < int(a):
                    raise ValueError(f"expected a range like 0-9, got {part!r}")
                seeds.extend(range(int(a), int(b) + 1))
            elif part.isdigit():
                seeds.append(int(part))
            else:
                raise ValueError(f"expected seeds like 0-9 or 0,3,5, got {text!r}")
    if not seeds or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in seeds):
        raise ValueError(f"expected non-negative integer seeds, got {text!r}")
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"a seed is given twice: {text!r}")
    return list(seeds)


def _override(key: str, value: Any) -> str:
    """``key=value`` in the syntax of ``--set`` (JSON values: lists, quoted strings, numbers)."""
    return f"{key}={json.dumps(value)}"


def read_spec(path: Path) -> SweepSpec:
    """A sweep spec file (TOML with a ``[sweep]`` table); ConfigError for anything wrong."""
    try:
        data = tomllib.loads(path.read_text())
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    if "sweep" not in data:
        raise ConfigError(f"{path}: not a sweep spec (no [sweep] table)")
    unknown = set(data) - {"sweep", "grid", "zip", "set"}
    if unknown:
        raise ConfigError(
            f"{path}: unknown table(s) {', '.join(sorted(unknown))}; a spec has sweep, grid, zip, set"
        )
    head = data["sweep"]
    extra = set(head) - {"config", "seeds", "metrics"}
    if extra:
        raise ConfigError(f"{path}: [sweep] has config, seeds, metrics; not {', '.join(sorted(extra))}")
    config = head.get("config")
    if config is not None and not Path(config).is_absolute() and (path.parent / config).exists():
        config = str(path.parent / config)  # a path relative to the spec
    try:
        seeds = parse_seeds(head.get("seeds", [0]))
    except ValueError as exc:
        raise ConfigError(f"{path}: seeds: {exc}") from None
    for table in ("grid", "zip"):
        for key, values in data.get(table, {}).items():
            if not isinstance(values, list) or not values:
                raise ConfigError(
                    f"{path}: [{table}] {key}: expected a non-empty list of values, got {values!r}"
                )
    return SweepSpec(
        config=config,
        grid=dict(data.get("grid", {})),
        zip=dict(data.get("zip", {})),
        seeds=seeds,
        set=[_override(k, v) for k, v in data.get("set", {}).items()],
        metrics=list(head.get("metrics", DEFAULT_METRICS)),
    )


def parse_grid(items: list[str]) -> dict[str, list[Any]]:
    """``--grid 'key=[v1, v2]'`` flags (JSON lists) as a dict; ConfigError if malformed."""
    grid: dict[str, list[Any]] = {}
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip()
        try:
            values = json.loads(text) if sep else None
        except json.JSONDecodeError:
            values = None
        if not key or not isinstance(values, list):
            raise ConfigError(f"--grid {item}: expected key=[JSON list of values]")
        if not values:
            raise ConfigError(f"--grid {item}: the list of values is empty")
        if key in grid:
            raise ConfigError(f"--grid {key}: given twice")
        grid[key] = values
    return grid


def points(spec: SweepSpec, fixed: list[str] | None = None) -> list[Point]:
    """Every run of ``spec`` (grid product x zip axis x seeds), each config checked.

    ``fixed`` are overrides from flags; one that fixes a varied key is refused.  Raises
    ConfigError (one line) for unequal zip lists, a varied key fixed by a flag, or any point
    whose config does not load.
    """
    fixed = list(fixed or [])
    lengths = {len(v) for v in spec.zip.values()}
    if len(lengths) > 1:
        raise ConfigError(
            "[zip] lists must have equal lengths, got "
            + ", ".join(f"{k}: {len(v)}" for k, v in spec.zip.items())
        )
    varied = set(spec.keys)
    for item in fixed + spec.set:
        key = item.partition("=")[0].strip()
        if key in varied:
            raise ConfigError(f"{key} is both varied by the sweep and fixed ({item})")
        if key == "sim.seed":
            raise ConfigError(f"sim.seed is the sweep's seeds; not {item}")
    base = load_config(spec.config)
    # Every axis is a list of {key: value} choices: one key per grid axis, all zip keys at once.
    axes: list[list[dict[str, Any]]] = [[{k: v} for v in values] for k, values in spec.grid.items()]
    if spec.zip:
        axes.append([{k: spec.zip[k][i] for k in spec.zip} for i in range(next(iter(lengths)))])
    version = platoon_version()
    out = []
    for combo in itertools.product(*axes):
        values: dict[str, Any] = {}
        for choice in combo:
            values.update(choice)
        for seed in spec.seeds:
            overrides = [*spec.set, *fixed, *(_override(k, v) for k, v in values.items()), f"sim.seed={seed}"]
            try:
                cfg = apply_overrides(base, overrides)
                check_plugins(cfg)
            except ConfigError as exc:
                raise ConfigError(
                    f"point {', '.join(f'{k}={json.dumps(v)}' for k, v in values.items())}: {exc}"
                ) from None
            # The config's own hash (sim.seed in it), the one a run's nodes compare, and the version.
            key = json.dumps({"config": config_hash(cfg), "version": version}, sort_keys=True)
            out.append(Point(values, seed, overrides, spec.config, hashlib.sha256(key.encode()).hexdigest()))
    return out


# ---------------------------------------------------------------------------------------- one run
#: The ``platoon run`` subprocesses under way in this process (for a stop to reach them).
RUNNING: set[subprocess.Popen] = set()


def stop_all() -> None:
    """Ask every run under way to stop as Ctrl-C would (SIGINT to its process group)."""
    for proc in list(RUNNING):
        try:
            os.killpg(proc.pid, signal.SIGINT)
        except ProcessLookupError:
            pass


#: A run's status in results.csv when it did not end within the sweep's ``--run-timeout``.
TIMED_OUT = 124


def _stop(proc: subprocess.Popen) -> None:
    """End a run's process group: SIGINT (its clean stop), SIGKILL after 10 s; gone already is fine."""
    for sig, wait in ((signal.SIGINT, 10.0), (signal.SIGKILL, None)):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            break  # the group is gone: nothing left to end
        try:
            proc.wait(timeout=wait)
            break
        except subprocess.TimeoutExpired:
            continue


def execute(
    point: Point, workdir: str, keep: str | None = None, remote: bool = False, timeout: float = 3600.0
) -> dict[str, Any]:
    """Run one point as ``platoon run`` in a subprocess and return its CSV row.

    The run's log folder and (with ``keep``) its recording go to ``workdir``/``keep``; paths in
    the row name this host when ``remote`` (a Dask worker: ``host:path``).  The subprocess is a
    process group of its own, ended with SIGINT (the run's clean stop) if this call is
    interrupted.
    """
    runs = Path(workdir) / "runs"
    runs.mkdir(parents=True, exist_ok=True)
    keep_dir = Path(keep) if keep else runs
    keep_dir.mkdir(parents=True, exist_ok=True)
    rec = RunPaths.of(point.run_id, folder=keep_dir).recording
    figures = RunPaths.of(point.run_id, folder=runs).metrics
    figures.unlink(missing_ok=True)
    cmd = [sys.executable, "-m", "platoon.commands.cli", "run"]
    if point.config is not None:
        cmd.append(str(point.config))
    for item in point.overrides:
        cmd += ["--set", item]
    cmd += ["--run-id", point.run_id, "--record", str(rec), "--json", str(figures), "--overwrite"]
    t0 = time.monotonic()
    proc = subprocess.Popen(
        cmd,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
        env=dict(own_code(), COLUMNS="200"),  # this platoon's run, whatever folder the sweep is in
    )
    RUNNING.add(proc)
    status: int | None = None
    try:
        _, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        # Too slow: stopped as Ctrl-C would, and a row of its own (status 124, as timeout(1)
        # gives), so the sweep goes on and keeps every other row.
        _stop(proc)
        err = (proc.communicate()[1] or "") + f"\nno result within --run-timeout {timeout:g} s"
        status = TIMED_OUT
    except BaseException:
        _stop(proc)  # interrupted (Ctrl-C, a cancelled task): stop the run as Ctrl-C would
        raise
    finally:
        RUNNING.discard(proc)
    wall = time.monotonic() - t0
    logs = RunPaths(rec).logs
    if logs.exists() and keep_dir != runs:
        shutil.move(str(logs), str(runs / logs.name))  # logs stay with the sweep, recordings apart
        logs = runs / logs.name
    data = json.loads(figures.read_text()) if figures.exists() else None
    if not keep:
        rec.unlink(missing_ok=True)
    host = socket.gethostname()
    where = (lambda p: f"{host}:{p}") if remote else str
    row = row_of(point, proc.returncode if status is None else status, wall, data)
    row["engine"] = "processes"
    row["log"] = where(logs)
    row["recording"] = where(rec) if keep and rec.exists() else ""
    if row["status"] != 0 and err.strip():
        row["error"] = err.strip().splitlines()[-1][:300]
    return row


def row_of(point: Point, status: int, wall: float, data: dict[str, Any] | None) -> dict[str, Any]:
    """The CSV row of a finished point from its ``platoon run --json`` figures (None: none)."""
    row: dict[str, Any] = {
        "run_id": point.run_id,
        "seed": point.seed,
        "status": status,
        "wall_s": round(wall, 3),
        "speed": math.nan,
        "hash": point.hash,
    }
    for key, value in point.values.items():
        row[key] = json.dumps(value)
    if data is None:
        return row
    # The sim time the run reached (a run a fault ended early ran less than its duration).
    sim, run_wall = data.get("sim_reached_s", data.get("sim_duration_s")), data.get("wall_time_s")
    if sim and run_wall:
        row["speed"] = round(sim / run_wall, 3)
    followers = data.get("followers") or {}
    keys = sorted(
        {k for m in followers.values() for k, v in m.items() if isinstance(v, (int, float, type(None)))}
    )
    for k in keys:
        vals = [m.get(k) for m in followers.values()]
        nums = [float(v) for v in vals if isinstance(v, (int, float)) and not isinstance(v, bool)]
        finite = [v for v in nums if math.isfinite(v)]
        row[f"{k}_min"] = min(finite) if finite else math.nan
        row[f"{k}_max"] = max(finite) if finite else math.nan
        row[f"{k}_mean"] = sum(finite) / len(finite) if finite else math.nan
    stability = data.get("string_stability") or {}
    for k in STABILITY:
        v = stability.get(k)
        row[k] = float(v) if isinstance(v, (int, float)) else math.nan
    return row


# ---------------------------------------------------------------------------------------- results
def read_rows(path: Path) -> list[dict[str, Any]]:
    """Rows of an existing results.csv (values as strings, numbers parsed), [] if none."""
    if not path.exists():
        return []
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    for r in rows:
        for k, v in list(r.items()):
            r[k] = _number(v)
    return rows


def _number(v: Any) -> Any:
    if not isinstance(v, str):
        return v
    try:
        return int(v)
    except ValueError:
        pass
    try:
        return float(v)
    except ValueError:
        return v


def columns_of(rows: list[dict[str, Any]], varied: list[str]) -> list[str]:
    """The CSV header: fixed columns, varied keys, metrics (sorted), log, recording, error."""
    seen = {k for r in rows for k in r}
    metrics = sorted(seen - set(FIXED_COLUMNS) - set(varied) - set(STABILITY) - {"log", "recording", "error"})
    tail = [c for c in ("log", "recording", "error") if c in seen or c != "error"]
    return [*FIXED_COLUMNS, *varied, *metrics, *STABILITY, *tail]


def write_rows(path: Path, rows: list[dict[str, Any]], varied: list[str]) -> None:
    """Write every row (atomically: a stop never leaves a half-written file)."""
    cols = columns_of(rows, varied)
    tmp = path.with_suffix(".csv.tmp")
    with tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({c: _cell(r.get(c, "")) for c in cols})
    tmp.replace(path)


def _cell(v: Any) -> Any:
    if isinstance(v, float) and math.isnan(v):
        return "NaN"
    return v


def summarise(rows: list[dict[str, Any]], varied: list[str], metrics: list[str]) -> list[dict[str, Any]]:
    """Per grid point (the varied keys' values): n, and mean, std (ddof 1), min, max per metric.

    Only successful runs (status 0) count; a metric that is NaN in a run is left out for it.
    """
    groups: dict[tuple, list[dict[str, Any]]] = {}
    for r in rows:
        if r.get("status") != 0:
            continue
        groups.setdefault(tuple(str(r.get(k, "")) for k in varied), []).append(r)
    out = []
    for key, members in groups.items():
        entry: dict[str, Any] = {"point": dict(zip(varied, key)), "n": len(members)}
        for m in metrics:
            vals = [
                float(r[m])
                for r in members
                if isinstance(r.get(m), (int, float)) and math.isfinite(float(r[m]))
            ]
            if vals:
                mean = sum(vals) / len(vals)
                std = (
                    math.sqrt(sum((v - mean) ** 2 for v in vals) / (len(vals) - 1))
                    if len(vals) > 1
                    else math.nan
                )
                entry[m] = {"mean": mean, "std": std, "min": min(vals), "max": max(vals), "n": len(vals)}
            else:
                entry[m] = {"mean": math.nan, "std": math.nan, "min": math.nan, "max": math.nan, "n": 0}
        out.append(entry)
    return out


def ranked(summary: list[dict[str, Any]], metric: str) -> list[dict[str, Any]]:
    """The summary's points ordered by ``metric``'s mean, smallest first; each with its ``rank``.

    A point without a value goes last; rank 1 is the best.
    """

    def key(entry: dict[str, Any]) -> tuple[bool, float]:
        mean = entry.get(metric, {}).get("mean", math.nan)
        return (not math.isfinite(mean), mean if math.isfinite(mean) else 0.0)

    out = sorted(summary, key=key)
    for i, entry in enumerate(out, 1):
        entry["rank"] = i
    return out


def known_metrics() -> list[str]:
    """Every metric column a sweep can summarise (per-follower keys with _min/_max/_mean)."""
    from platoon.analysis.metrics import FOLLOWER_METRICS

    return [f"{k}_{s}" for k in FOLLOWER_METRICS for s in ("min", "max", "mean")] + STABILITY
