"""A recording as tables: one per kind of message, units in the column names.

``tables(rec)`` returns plain columns (name -> list) and needs nothing beyond the standard
library; ``dataframes(rec)`` the same as pandas DataFrames (the ``platoon[analysis]`` extra);
``write_tables`` writes them as CSV or Parquet (pyarrow).  The tables:

``poses``
    Ground truth, one row per ``world/<robot>/pose`` message: robot, tick, substep (integers to
    match on: the physics substeps since the start, as tick and substep; a tick's start is its
    substep 0), t_s, x_m, y_m, theta_rad.
``commands``
    One row per ``cmd/<robot>`` message: robot, tick, t_s, omega_l_rad_s, omega_r_rad_s,
    ``applied`` (the world took it for its tick: in lockstep always, in realtime unless it came
    after the deadline) and ``effective_t_s``, the instant it took effect (t_s; empty if never).
``frames``
    One row per ``camera/<robot>/pose`` message: robot, capture_t_s, delivered_t_s (the tick at
    which ``camera/ready`` counted it as sent), x_m, y_m, theta_rad.
``diagnostics``
    One row per ``mpc/<robot>/diagnostics`` message, flattened: robot, then every key (times in
    seconds, distances in metres named so: ``t_s``, ``own_t_s``, ``d_des_m``, ...; a list of
    numbers as one column per element, ``reference_0``, ...; deeper values as JSON text).
``events``
    One row per ``world/events`` message: t_s, kind, robots (space-separated), tick; and one per
    fault of the scenario (``control/fault``): kind ``fault:<kind>``, the node in robots.
``leader_events``
    The leader path's events from the recording's metadata: t_s, name.
``plans``
    Issue 27's radio: one row per plan delivered (``radio/ready``): tick, t_s (its arrival),
    receiver, sender, made_tick, made_t_s, age_s.  Empty without a radio.
``topology``
    Issue 27's maneuvers: one row per chain in force (``topology``): tick, t_s, chain
    (space-separated, leader first).  Empty without events.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

from platoon.analysis.metrics import leader_events
from platoon.io.recording import Recording

__all__ = ["FORMATS", "TABLES", "tables", "dataframes", "write_tables"]

#: The tables, in the order they are written.
TABLES = ("poses", "commands", "frames", "diagnostics", "events", "leader_events", "plans", "topology")
FORMATS = ("csv", "parquet")

#: Diagnostics keys and the unit suffix of their column.
_UNITS = {
    "t": "t_s",
    "own_t": "own_t_s",
    "lead_t": "lead_t_s",
    "step_start": "step_start_s",
    "d_des": "d_des_m",
    "margin": "margin_m",
    "solve_ms": "solve_ms",
    "solver_ms": "solver_ms",
    "plan_age": "plan_age_s",
    "leader_plan_age": "leader_plan_age_s",
}


def _robots(rec: Recording, kind: str, leaf: str | None = None) -> dict[str, str]:
    """Robot -> topic suffix, for the topics ``<kind>/<robot>`` (or ``<kind>/<robot>/<leaf>``)."""
    out = {}
    for topic in rec.messages:
        parts = topic.split("/")  # platoon, run, kind, robot[, leaf]
        if parts[2:3] == [kind] and parts[4:] == ([leaf] if leaf else []) and len(parts) > 3:
            out[parts[3]] = "/".join(parts[2:])
    return dict(sorted(out.items()))


def _columns(rows: list[dict[str, Any]], order: list[str]) -> dict[str, list[Any]]:
    names = list(order) + sorted({k for r in rows for k in r} - set(order))
    return {n: [r.get(n) for r in rows] for n in names}


def _poses(rec: Recording) -> dict[str, list[Any]]:
    # Integers to match on (t_s is a float): the physics substeps since the start, as tick and
    # substep of it; a pose at a tick's start is that tick's substep 0.
    substeps = int(rec.config.get("world", {}).get("substeps", 4))
    dt = float(rec.config.get("mpc", {}).get("Ts", 0.11)) / substeps
    rows = []
    for robot, suffix in _robots(rec, "world", "pose").items():
        for m in rec.topic(suffix):
            n = round(m["t"] / dt) if isinstance(m.get("t"), (int, float)) else None
            tick, sub = (n // substeps, n % substeps) if n is not None else (None, None)
            rows.append({"robot": robot, "tick": tick, "substep": sub, "t_s": m.get("t"), "x_m": m.get("x"),
                         "y_m": m.get("y"), "theta_rad": m.get("theta")})  # fmt: skip
    return _columns(rows, ["robot", "tick", "substep", "t_s", "x_m", "y_m", "theta_rad"])


def _commands(rec: Recording) -> dict[str, list[Any]]:
    taken: dict[Any, set[str]] = {}
    for m in rec.topic("timing/world"):
        if isinstance(m.get("arrivals"), dict):
            taken[m.get("tick")] = set(m["arrivals"])
    rows = []
    for robot, suffix in _robots(rec, "cmd").items():
        for m in rec.topic(suffix):
            tick = m.get("tick")
            # Recordings before timing/world: every command counted as taken.
            applied = robot in taken[tick] if tick in taken else not taken
            rows.append({"robot": robot, "tick": tick, "t_s": m.get("t"), "omega_l_rad_s": m.get("omega_l"),
                         "omega_r_rad_s": m.get("omega_r"), "applied": applied,
                         "effective_t_s": m.get("t") if applied else None})  # fmt: skip
    return _columns(
        rows, ["robot", "tick", "t_s", "omega_l_rad_s", "omega_r_rad_s", "applied", "effective_t_s"]
    )


def _frames(rec: Recording) -> dict[str, list[Any]]:
    readies = sorted(rec.topic("camera/ready"), key=lambda m: m.get("tick", -1))
    rows = []
    for robot, suffix in _robots(rec, "camera", "pose").items():
        frames = rec.topic(suffix)  # in the order they arrived, as camera/ready counts them
        delivered: list[float | None] = [None] * len(frames)
        taken = 0
        for ready in readies:
            sent = ready.get("sent", {}).get(robot, 0) if isinstance(ready.get("sent"), dict) else 0
            for i in range(taken, min(sent, len(frames))):
                delivered[i] = ready.get("t")
            taken = max(taken, sent)
        for m, at in zip(frames, delivered):
            rows.append({"robot": robot, "capture_t_s": m.get("t"), "delivered_t_s": at, "x_m": m.get("x"),
                         "y_m": m.get("y"), "theta_rad": m.get("theta")})  # fmt: skip
    return _columns(rows, ["robot", "capture_t_s", "delivered_t_s", "x_m", "y_m", "theta_rad"])


def _flat(msg: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in msg.items():
        name = _UNITS.get(key, key)
        if isinstance(value, list) and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in value
        ):
            for i, v in enumerate(value):
                out[f"{name}_{i}"] = v
        elif isinstance(value, (list, dict)):
            out[name] = json.dumps(value, separators=(",", ":"))
        else:
            out[name] = value
    return out


def _diagnostics(rec: Recording) -> dict[str, list[Any]]:
    rows: list[dict[str, Any]] = []
    for robot, suffix in _robots(rec, "mpc", "diagnostics").items():
        rows.extend({"robot": robot, **_flat(m)} for m in rec.topic(suffix))
    return _columns(rows, ["robot", "tick", "t_s"])


def _events(rec: Recording) -> dict[str, list[Any]]:
    rows: list[dict[str, Any]] = [
        {"t_s": m.get("t"), "kind": m.get("kind"), "robots": " ".join(map(str, m.get("robots") or [])),
         "tick": m.get("tick")}
        for m in rec.topic("world/events")
    ]  # fmt: skip
    # The scenario's faults (control/fault, the launcher's): kind "fault:<kind>", the node in robots.
    rows += [
        {"t_s": m.get("t"), "kind": f"fault:{m.get('fault')}", "robots": m.get("node"), "tick": m.get("tick")}
        for m in rec.topic("control/fault")
    ]
    rows.sort(key=lambda r: (r["t_s"] is None, r["t_s"] or 0.0))
    return _columns(rows, ["t_s", "kind", "robots", "tick"])


def _plans(rec: Recording) -> dict[str, list[Any]]:
    rows = []
    for ready in rec.topic("radio/ready"):
        plans, now = ready.get("plans"), ready.get("t")
        if not isinstance(plans, dict) or not isinstance(now, (int, float)):
            continue
        for receiver, got in plans.items():
            for p in got if isinstance(got, list) else []:
                if not isinstance(p, dict) or not isinstance(p.get("t"), (int, float)):
                    continue
                row = {"tick": ready.get("tick"), "t_s": now, "receiver": receiver, "sender": p.get("robot")}
                row.update(made_tick=p.get("tick"), made_t_s=p["t"], age_s=round(now - p["t"], 9))
                rows.append(row)
    return _columns(rows, ["tick", "t_s", "receiver", "sender", "made_tick", "made_t_s", "age_s"])


def _topology(rec: Recording) -> dict[str, list[Any]]:
    rows = [
        {"tick": m.get("tick"), "t_s": m.get("t"), "chain": " ".join(map(str, m.get("chain") or []))}
        for m in rec.topic("topology")
    ]
    return _columns(rows, ["tick", "t_s", "chain"])


def tables(rec: Recording) -> dict[str, dict[str, list[Any]]]:
    """Every table of :data:`TABLES` as columns (name -> values), rows in recording order."""
    lead = [{"t_s": e["t"], "name": e["name"]} for e in leader_events(rec)]
    return {
        "poses": _poses(rec),
        "commands": _commands(rec),
        "frames": _frames(rec),
        "diagnostics": _diagnostics(rec),
        "events": _events(rec),
        "leader_events": _columns(lead, ["t_s", "name"]),
        "plans": _plans(rec),
        "topology": _topology(rec),
    }


def dataframes(rec: Recording) -> dict[str, Any]:
    """:func:`tables` as pandas DataFrames (``pip install 'platoon[analysis]'``)."""
    import pandas as pd

    return {name: pd.DataFrame(cols) for name, cols in tables(rec).items()}


def _cell(v: Any) -> Any:
    return "" if v is None or (isinstance(v, float) and math.isnan(v)) else v


def write_tables(rec: Recording, out: Path, fmt: str = "csv") -> dict[str, Path]:
    """Write every table into ``out`` as ``<table>.csv`` or ``<table>.parquet``; returns the paths."""
    out.mkdir(parents=True, exist_ok=True)
    paths = {}
    for name, cols in tables(rec).items():
        path = out / f"{name}.{fmt}"
        if fmt == "parquet":
            import pyarrow as pa
            import pyarrow.parquet as pq

            pq.write_table(pa.table(cols), path)
        else:
            with open(path, "w", newline="") as f:
                w = csv.writer(f)
                w.writerow(cols)
                w.writerows(zip(*(map(_cell, c) for c in cols.values())))
        paths[name] = path
    return paths
