"""``platoon sweep``: real runs per point, rows equal to their reports, reruns, stops and Dask.

On both engines: the local engine's worker processes (the default) and a ``platoon run`` of
processes per point; their rows are the same but for what is machine time.
"""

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
from platoon.studies.sweep import DEFAULT_METRICS, SweepSpec, parse_seeds, points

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


ENGINES = ("local", "processes")
#: Columns that are the machine's, not the run's: they differ between any two runs.
MACHINE = {"run_id", "wall_s", "speed", "log", "recording", "engine"}
#: The log each engine's run writes.
LOG = {"local": "local.log", "processes": "launcher.log"}


def machine(column: str) -> bool:
    return column in MACHINE or column.startswith("solve_ms_")


@pytest.fixture(scope="module")
def sweeps(tmp_path_factory):
    """The 2 x 2 sweep on each engine, two at a time, recordings kept: engine -> (out, result, time)."""
    out = {}
    for engine in ENGINES:
        folder = tmp_path_factory.mktemp("sweep") / engine
        t0 = time.monotonic()
        res = cli(
            "sweep", *SWEEP, "--jobs", "2", "--keep-recordings", "--out", str(folder), "--engine", engine
        )
        out[engine] = (folder, res, time.monotonic() - t0)
    return out


#: The tests that read :func:`sweeps` share one worker (``--dist loadgroup``): computed once.
SHARED = pytest.mark.xdist_group("sweeps")


@pytest.fixture(params=ENGINES)
def local(request, sweeps):
    """One engine's sweep (see :func:`sweeps`)."""
    return sweeps[request.param]


@SHARED
def test_a_sweep_is_real_runs_whose_rows_are_their_reports(local):
    out, res, _ = local
    engine = out.name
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
        assert r["engine"] == engine
        assert Path(r["log"]).is_dir() and (Path(r["log"]) / LOG[engine]).exists()
        # The oracle: `platoon report`'s analysis of the kept recording.
        m = summary(read_recording(r["recording"]))
        f1 = m["followers"]["f1"]
        for key, value in f1.items():
            for agg in ("min", "max", "mean"):
                assert close(r[f"{key}_{agg}"], float(value)), (key, agg, r[f"{key}_{agg}"], value)
        assert r["max_peak_ratio"] == "NaN"  # one follower: no ratio along a chain
        assert read_recording(r["recording"]).config["mpc"]["horizon"] == int(r["mpc.horizon"])
    md = (out / "summary.md").read_text()
    assert md.count("mpc.horizon=") == 2
    # Kinds compare on the common yardstick by default, and the summary says which is which.
    assert "common_spacing_error_rms_m_mean mean" in md and "own declared d_des" in md
    assert len(list((out / "figures").glob("*.png"))) == len(DEFAULT_METRICS)


@SHARED
def test_the_same_sweep_again_runs_nothing(local):
    out, _, first = local
    before = (out / "results.csv").read_text()
    figs = {p: p.stat().st_mtime_ns for p in (out / "figures").glob("*.png")}
    t0 = time.monotonic()
    # On the other engine: a row is a run's, whichever engine ran it.
    other = next(e for e in ENGINES if e != out.name)
    res = cli("sweep", *SWEEP, "--jobs", "2", "--keep-recordings", "--out", str(out), "--engine", other)
    took = time.monotonic() - t0
    assert res.returncode == 0, res.stderr
    assert "0 to run" in res.stdout
    assert took <= max(0.1 * first, 3.0), (took, first)
    assert rows_of(out / "results.csv") == [dict(r) for r in csv.DictReader(before.splitlines())]
    assert {p: p.stat().st_mtime_ns for p in (out / "figures").glob("*.png")} == figs  # not redrawn


@SHARED
def test_both_engines_give_the_same_rows_but_machine_time(sweeps):
    a, b = ({r["hash"]: r for r in rows_of(sweeps[e][0] / "results.csv")} for e in ENGINES)
    assert set(a) == set(b) and len(a) == 4
    for h, row in a.items():
        assert list(row) == list(b[h])  # the same columns, in the same order
        differ = {k for k in row if row[k] != b[h][k] and not machine(k)}
        assert not differ, {k: (row[k], b[h][k]) for k in differ}


@pytest.mark.parametrize("engine", ENGINES)
def test_ctrl_c_keeps_the_finished_rows_and_leaves_no_process(tmp_path, command_lines, engine):
    out = tmp_path / "stopped"
    # The same sweep both times (the second resumes the first).
    # Long enough that runs are under way when the stop comes (a local point is the shorter).
    duration = "15" if engine == "local" else "3"
    sweep = ["sweep", "--grid", "mpc.horizon=[1,2]", "--seeds", "0-1", "--duration", duration, "--jobs", "2"]
    sweep += ["--out", str(out), "--engine", engine]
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
    assert 1 <= len(rows) < 4 and all(r["status"] == "0" for r in rows)
    # Reaped before the sweep exited (every run of this sweep names its folder).
    assert not command_lines(str(out)), command_lines(str(out))
    # And on again: only the rest runs.
    res = cli(*sweep)
    assert res.returncode == 0, res.stderr
    assert f"{len(rows)} done before, {4 - len(rows)} to run" in res.stdout
    assert len(rows_of(out / "results.csv")) == 4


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


@SHARED
def test_a_dask_scheduler_gives_the_same_rows(sweeps, tmp_path):
    import distributed  # a test extra, like the rest of the sweep's cluster path

    out, _, _ = sweeps["processes"]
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
    for r in there:
        mine = here[r["hash"]]
        for k, v in r.items():
            if not machine(k):
                assert v == mine[k], (k, v, mine[k])
        assert ":" in r["log"]  # host:path, a worker's filesystem


@pytest.mark.parametrize("engine", ENGINES)
def test_a_run_that_hangs_is_a_row_of_its_own_and_the_sweep_goes_on(tmp_path, command_lines, engine):
    # The 3600 s run cannot end within the run timeout: it stands for a run that hangs.
    out = tmp_path / "hung"
    res = cli(
        "sweep", "--grid", "sim.duration=[2,3600]", "--seeds", "0", "--run-timeout", "6", "--out", str(out),
        "--engine", engine,
    )  # fmt: skip
    assert res.returncode == 1, res.stdout + res.stderr
    rows = {r["sim.duration"]: r for r in rows_of(out / "results.csv")}
    assert set(rows) == {"2", "3600"}
    assert rows["2"]["status"] == "0" and math.isfinite(float(rows["2"]["min_gap_m_min"]))
    hung = rows["3600"]
    assert hung["status"] == "124" and "run-timeout" in hung["error"], hung
    assert Path(hung["log"]).is_dir() and (Path(hung["log"]) / ("world.log" if engine == "processes" else
                                                                 "local.log")).exists()  # fmt: skip
    assert not command_lines(str(out)), command_lines(str(out))


CRASHER = """
import os
from platoon.control.protocol import Decision


class Crash:
    def __init__(self, cfg, robot, rng):
        self.seed = cfg.sim.seed

    def decide(self, obs):
        if self.seed == 1 and obs.tick == 5:
            os._exit(3)  # the whole worker goes, as a segfault in a C library would take it
        return Decision((1.0, 1.0), 0.2)
"""


def test_a_worker_that_dies_gives_its_point_a_row_and_the_others_go_on(tmp_path, command_lines):
    (tmp_path / "crasher.py").write_text(CRASHER)
    out = tmp_path / "crash"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")])}
    res = cli(
        "sweep", "--seeds", "0-3", "--duration", "2", "--set", "controller.kind=crasher:Crash",
        "--jobs", "2", "--out", str(out), env=env,
    )  # fmt: skip
    assert res.returncode == 1, res.stdout + res.stderr
    rows = {r["seed"]: r for r in rows_of(out / "results.csv")}
    assert sorted(rows) == ["0", "1", "2", "3"]
    assert rows["1"]["status"] == "3" and "worker died" in rows["1"]["error"], rows["1"]
    assert all(rows[s]["status"] == "0" for s in ("0", "2", "3"))
    assert not command_lines(str(out)), command_lines(str(out))


def test_a_point_run_after_others_in_one_worker_is_the_point_alone(tmp_path):
    """Nothing of one point reaches the next: the third point of a worker, byte for byte, alone."""
    from platoon.analysis.identity import differences
    from platoon.studies.pool import run_point

    spec = SweepSpec(config=None, grid={"platoon.followers": [2, 1, 3]}, seeds=[4])
    pts = points(spec, ["sim.duration=3", 'platoon.topology="predecessor"'])
    keep = tmp_path / "one"
    for p in pts:  # one after the other, in this process
        assert run_point(p, str(tmp_path), str(keep))["status"] == 0
    code = (
        "import sys; from platoon.studies.pool import run_point; "
        "from platoon.studies.sweep import SweepSpec, points; "
        "p = points(SweepSpec(config=None, grid={'platoon.followers': [3]}, seeds=[4]), "
        "['sim.duration=3', 'platoon.topology=\"predecessor\"'])[0]; "
        f"sys.exit(run_point(p, {str(tmp_path)!r}, {str(tmp_path / 'alone')!r})['status'])"
    )
    assert subprocess.run([sys.executable, "-c", code], timeout=120).returncode == 0
    name = f"{pts[-1].run_id}.mcap"
    assert pts[-1].run_id in name and (tmp_path / "alone" / name).exists()
    assert not differences(read_recording(keep / name), read_recording(tmp_path / "alone" / name))


def test_the_summary_ranks_points_by_a_metric_smallest_first_and_unknown_ones_last():
    from platoon.studies.sweep import ranked

    nan = math.nan
    entries = [{"point": {"k": i}, "m": {"mean": v}} for i, v in enumerate([0.3, nan, 0.1, 0.2])]
    out = ranked(entries, "m")
    assert [e["point"]["k"] for e in out] == [2, 3, 0, 1] and [e["rank"] for e in out] == [1, 2, 3, 4]


def test_an_unknown_rank_metric_is_one_line(tmp_path):
    out = subprocess.run(
        [sys.executable, "-m", "platoon.commands.cli", "sweep", "--rank", "nonsense",
         "--out", str(tmp_path / "s")],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert (
        out.returncode == 2
        and "--rank: unknown metric 'nonsense'" in out.stderr
        and "Traceback" not in out.stderr
    )
