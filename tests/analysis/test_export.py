"""`platoon export`: a real K = 3 recording as tables, checked against the recording and the report."""

from __future__ import annotations

import csv
import math
import subprocess
import sys
from collections import defaultdict

import pytest

from agents.local import LocalEngine
from platoon.analysis.export import TABLES, dataframes, tables
from platoon.analysis.metrics import summary
from platoon.config import load_config
from platoon.io.recording import read_recording

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    over = ["platoon.followers=3", "sim.duration=4.0", 'leader.profile="lane_change"']
    # The local engine: its recording is a processes run's, byte for byte (tests/runtime/test_engines.py).
    res = LocalEngine(load_config(None, over), record=tmp_path_factory.mktemp("export") / "k3.mcap").run()
    assert res.ok
    return res.recording


def cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "platoon.commands.cli", *args], capture_output=True, text=True, timeout=120
    )


def read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def count(rec, kind, leaf=None):
    n = 0
    for topic, msgs in rec.messages.items():
        parts = topic.split("/")
        if len(parts) > 3 and parts[2] == kind and parts[4:] == ([leaf] if leaf else []):
            n += len(msgs)
    return n


def test_the_tables_have_a_row_per_message_and_rebuild_the_min_gap(recording, tmp_path):
    out = cli("export", str(recording), "--out", str(tmp_path / "csv"))
    assert out.returncode == 0, out.stderr
    rec = read_recording(recording)
    rows = {name: read_csv(tmp_path / "csv" / f"{name}.csv") for name in TABLES}
    assert len(rows["poses"]) == count(rec, "world", "pose") > 0
    assert len(rows["commands"]) == count(rec, "cmd") > 0
    assert len(rows["frames"]) == count(rec, "camera", "pose") > 0
    assert len(rows["diagnostics"]) == count(rec, "mpc", "diagnostics") > 0
    assert len(rows["events"]) == len(rec.topic("world/events"))
    assert [r["name"] for r in rows["leader_events"]] == [
        "lane_change_start",
        "lane_change_end",
        "decel_start",
    ]
    # Lockstep: every command took effect at its own tick.
    assert all(r["applied"] == "True" and r["effective_t_s"] == r["t_s"] for r in rows["commands"])
    # A frame is delivered after it is captured, by about the camera's latency.
    lat = [float(r["delivered_t_s"]) - float(r["capture_t_s"]) for r in rows["frames"] if r["delivered_t_s"]]
    assert len(lat) > 0.9 * len(rows["frames"]) and min(lat) >= 0 and max(lat) < 0.05 + 0.11 + 1e-9
    assert {"robot", "tick", "t_s", "d_des_m", "reference_0", "solve_ms"} <= set(rows["diagnostics"][0])
    # The report's min_gap_m from the exported ground truth alone.
    at = defaultdict(dict)
    for r in rows["poses"]:
        at[float(r["t_s"])][r["robot"]] = (float(r["x_m"]), float(r["y_m"]))
    names = ["leader", "f1", "f2", "f3"]
    gaps = {f: min(math.dist(p[f], p[prev]) for p in at.values() if f in p and prev in p)
            for prev, f in zip(names, names[1:])}  # fmt: skip
    report = summary(rec)["followers"]
    for f, gap in gaps.items():
        assert gap == pytest.approx(report[f]["min_gap_m"], abs=1e-12)
    # Poses carry integers to match on (issue 36, item 7): t_s = (tick * substeps + substep) * dt.
    cfg = rec.config
    substeps, Ts = cfg["world"]["substeps"], cfg["mpc"]["Ts"]
    for r in rows["poses"]:
        tick, sub = int(r["tick"]), int(r["substep"])
        assert 0 <= sub < substeps and float(r["t_s"]) == round((tick * substeps + sub) * Ts / substeps, 9)
    commands = {(r["robot"], r["tick"]) for r in rows["commands"]}
    starts = {
        (r["robot"], r["tick"]) for r in rows["poses"] if r["substep"] == "0" and r["robot"] != "leader"
    }
    assert {c for c in commands if c[0] != "leader"} <= starts  # a command's tick has its pose at the start


def test_parquet_and_dataframes_hold_the_same_tables(recording, tmp_path):
    import pyarrow.parquet as pq

    out = cli("export", str(recording), "--out", str(tmp_path / "pq"), "--format", "parquet")
    assert out.returncode == 0, out.stderr
    rec = read_recording(recording)
    cols, frames = tables(rec), dataframes(rec)
    for name in TABLES:
        table = pq.read_table(tmp_path / "pq" / f"{name}.parquet")
        assert table.num_rows == len(frames[name]) == len(next(iter(cols[name].values()), []))
        assert table.column_names == list(frames[name].columns)
    assert frames["poses"]["x_m"].tolist() == cols["poses"]["x_m"]


def test_bad_export_input_is_one_line(recording, tmp_path):
    for args in (["--format", "xlsx"], ["--out", "/proc/nope"]):
        argv = ["export", str(recording), "--out", str(tmp_path / "x"), *args]
        out = cli(*argv)
        assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1, out.stderr
