"""``platoon sweep``: real runs per point, rows equal to their reports, reruns, stops and Dask."""

from __future__ import annotations

import csv
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from platoon.analysis.metrics import summary
from platoon.io.recording import read_recording
from platoon.studies.sweep import SweepSpec, parse_seeds, points

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]
SWEEP = ["--grid", "mpc.horizon=[1,2]", "--seeds", "0-1", "--duration", "3"]


def cli(*args, timeout=300, **kwargs):
    return subprocess.run(
        [sys.executable, "-m", "platoon.commands.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        **kwargs,
    )


def rows_of(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def close(a: str, b: float) -> bool:
    x = float(a)
    return (math.isnan(x) and math.isnan(b)) or math.isclose(x, b, rel_tol=1e-9, abs_tol=1e-12)


def test_seeds_and_points_expand_as_written():
    assert parse_seeds("0-3") == [0, 1, 2, 3] and parse_seeds("0,3,5") == [0, 3, 5]
    spec = SweepSpec(
        config=None,
        grid={"mpc.horizon": [1, 2]},
        zip={"camera.fps": [15, 30], "camera.latency": [0.1, 0.05]},
        seeds=[0, 1],
    )
    pts = points(spec)
    assert len(pts) == 2 * 2 * 2
    assert {(p.values["mpc.horizon"], p.values["camera.fps"], p.values["camera.latency"]) for p in pts} == {
        (1, 15, 0.1), (1, 30, 0.05), (2, 15, 0.1), (2, 30, 0.05)
    }  # fmt: skip
    assert len({p.hash for p in pts}) == len(pts) and all(
        p.overrides[-1] == f"sim.seed={p.seed}" for p in pts
    )


@pytest.fixture(scope="module")
def local(tmp_path_factory):
    """The 2 x 2 sweep, two at a time, recordings kept; and its time."""
    out = tmp_path_factory.mktemp("sweep") / "local"
    t0 = time.monotonic()
    res = cli("sweep", *SWEEP, "--jobs", "2", "--keep-recordings", "--out", str(out))
    return out, res, time.monotonic() - t0


def test_a_sweep_is_real_runs_whose_rows_are_their_reports(local):
    out, res, _ = local
    assert res.returncode == 0, res.stdout + res.stderr
    rows = rows_of(out / "results.csv")
    assert len(rows) == 4
    assert sorted((r["mpc.horizon"], r["seed"]) for r in rows) == [
        ("1", "0"),
        ("1", "1"),
        ("2", "0"),
        ("2", "1"),
    ]
    for r in rows:
        assert r["status"] == "0" and float(r["wall_s"]) > 0 and float(r["speed"]) > 0
        assert Path(r["log"]).is_dir() and (Path(r["log"]) / "launcher.log").exists()
        # The oracle: `platoon report`'s analysis of the kept recording.
        m = summary(read_recording(r["recording"]))
        f1 = m["followers"]["f1"]
        for key, value in f1.items():
            for agg in ("min", "max", "mean"):
                assert close(r[f"{key}_{agg}"], float(value)), (key, agg, r[f"{key}_{agg}"], value)
        assert r["max_peak_ratio"] == "NaN"  # one follower: no ratio along a chain
        assert read_recording(r["recording"]).config["mpc"]["horizon"] == int(r["mpc.horizon"])
    assert (out / "summary.md").read_text().count("mpc.horizon=") == 2
    assert len(list((out / "figures").glob("*.png"))) == 5


def test_the_same_sweep_again_runs_nothing(local):
    out, _, first = local
    before = (out / "results.csv").read_text()
    figs = {p: p.stat().st_mtime_ns for p in (out / "figures").glob("*.png")}
    t0 = time.monotonic()
    res = cli("sweep", *SWEEP, "--jobs", "2", "--keep-recordings", "--out", str(out))
    took = time.monotonic() - t0
    assert res.returncode == 0, res.stderr
    assert "0 to run" in res.stdout
    assert took <= max(0.1 * first, 3.0), (took, first)
    assert rows_of(out / "results.csv") == [dict(r) for r in csv.DictReader(before.splitlines())]
    assert {p: p.stat().st_mtime_ns for p in (out / "figures").glob("*.png")} == figs  # not redrawn


def test_ctrl_c_keeps_the_finished_rows_and_leaves_no_process(tmp_path, command_lines):
    out = tmp_path / "stopped"
    # The same sweep both times (the second resumes the first).
    sweep = ["sweep", "--grid", "mpc.horizon=[1,2]", "--seeds", "0-2", "--duration", "4", "--jobs", "2"]
    sweep += ["--out", str(out)]
    proc = subprocess.Popen(
        [sys.executable, "-m", "platoon.commands.cli", *sweep],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not (
            (out / "results.csv").exists() and len(rows_of(out / "results.csv")) >= 1
        ):
            time.sleep(0.2)
        assert (out / "results.csv").exists(), "no run finished"
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 130, stdout + stderr
    rows = rows_of(out / "results.csv")
    assert 1 <= len(rows) < 6 and all(r["status"] == "0" for r in rows)
    # Reaped before the sweep exited (every run of this sweep names its folder).
    assert not command_lines(str(out)), command_lines(str(out))
    # And on again: only the rest runs.
    res = cli(*sweep)
    assert res.returncode == 0, res.stderr
    assert f"{len(rows)} done before, {6 - len(rows)} to run" in res.stdout
    assert len(rows_of(out / "results.csv")) == 6


@pytest.mark.parametrize(
    "spec, says",
    [
        ('[sweep]\nseeds = "0-1"\n[grid]\n"mpc.nosuch" = [1, 2]\n', "nosuch"),
        ('[sweep]\nseeds = "0-1"\n[grid]\n"mpc.horizon" = [1, 9]\n', "mpc.horizon"),
        ('[sweep]\nseeds = "0-1"\n[grid]\n"mpc.horizon" = []\n', "empty"),
        ('[sweep]\nseeds = "0-1"\n[zip]\n"mpc.horizon" = [1, 2]\n"sim.duration" = [3]\n', "equal lengths"),
        ('[sweep]\nseeds = "3-1"\n', "seeds"),
        ("[sweep]\nseed = 1\n", "[sweep] has"),
    ],
)
def test_a_bad_spec_is_one_line_and_no_run(tmp_path, spec, says):
    path = tmp_path / "spec.toml"
    path.write_text(spec)
    out = tmp_path / "out"
    res = cli("sweep", str(path), "--out", str(out))
    assert res.returncode == 2 and says in res.stderr, res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and "Traceback" not in res.stderr
    assert not out.exists()


def test_a_flag_may_not_fix_what_the_grid_varies(tmp_path):
    res = cli("sweep", "--grid", "mpc.horizon=[1,2]", "--horizon", "2", "--out", str(tmp_path / "o"))
    assert res.returncode == 2 and "both varied" in res.stderr and len(res.stderr.strip().splitlines()) == 1


def test_the_paper_claims_spec_loads_as_shipped():
    from platoon.studies.sweep import read_spec

    spec = read_spec(ROOT / "configs" / "sweeps" / "paper_claims.toml")
    pts = points(spec)
    assert len(pts) == 4 * 10 and spec.seeds == list(range(10))
    assert {(p.values["mpc.horizon"], tuple(p.values["mpc.R"])) for p in pts} == {
        (1, (0.0, 0.0)), (1, (5e-5, 5e-5)), (2, (0.0, 0.0)), (2, (5e-5, 5e-5))
    }  # fmt: skip


def test_a_dask_scheduler_gives_the_same_rows(local, tmp_path):
    import distributed  # a test extra, like the rest of the sweep's cluster path

    out, _, _ = local
    cluster = distributed.LocalCluster(
        host="127.0.0.1", n_workers=1, threads_per_worker=2, processes=True, dashboard_address=None
    )
    try:
        res = cli("sweep", *SWEEP, "--scheduler", cluster.scheduler_address, "--out", str(tmp_path / "dask"))
    finally:
        cluster.close()
    assert res.returncode == 0, res.stdout + res.stderr
    here = {r["hash"]: r for r in rows_of(out / "results.csv")}
    there = rows_of(tmp_path / "dask" / "results.csv")
    assert len(there) == 4
    skip = {"run_id", "wall_s", "speed", "log", "recording"}
    for r in there:
        mine = here[r["hash"]]
        for k, v in r.items():
            if k in skip or k.startswith("solve_ms_"):
                continue
            assert v == mine[k], (k, v, mine[k])
        assert ":" in r["log"]  # host:path, a worker's filesystem


def test_a_run_that_hangs_is_a_row_of_its_own_and_the_sweep_goes_on(tmp_path, command_lines):
    # The 400 s run cannot end within the run timeout: it stands for a run that hangs.
    out = tmp_path / "hung"
    res = cli(
        "sweep", "--grid", "sim.duration=[2,400]", "--seeds", "0", "--run-timeout", "6", "--out", str(out)
    )
    assert res.returncode == 1, res.stdout + res.stderr
    rows = {r["sim.duration"]: r for r in rows_of(out / "results.csv")}
    assert set(rows) == {"2", "400"}
    assert rows["2"]["status"] == "0" and math.isfinite(float(rows["2"]["min_gap_m_min"]))
    hung = rows["400"]
    assert hung["status"] == "124" and "run-timeout" in hung["error"]
    assert Path(hung["log"]).is_dir() and (Path(hung["log"]) / "world.log").exists()
    assert not command_lines(str(out)), command_lines(str(out))
