import json
import math
import subprocess
import sys

import pytest

#: Every test here starts real processes.
pytestmark = pytest.mark.slow


def run(*args, timeout=120):
    return subprocess.run(
        [sys.executable, "-m", "platoon.tools.cli", *args], capture_output=True, text=True, timeout=timeout
    )


def test_demo_runs_and_reports():
    out = run("demo")
    assert out.returncode == 0, out.stderr
    assert "never closer than d_safe" in out.stdout and "f1" in out.stdout


def test_bench_smoke(tmp_path):
    path = tmp_path / "bench.json"
    out = run("bench", "--cases", "6", "--horizons", "1,2", "--json", str(path))
    assert out.returncode == 0, out.stderr
    rows = json.loads(path.read_text())
    assert [r["horizon"] for r in rows] == [1, 2]
    assert all(r["feasibility_mismatches"] == 0 and r["max_cost_diff"] <= 1e-6 for r in rows)


def test_bench_platoon_smoke(tmp_path):
    """The platoon benchmark on a short real run: every figure it promises is there."""
    path = tmp_path / "platoon.json"
    out = run(
        "bench-platoon",
        "--ks",
        "2",
        "--duration",
        "3",
        "--realtime-duration",
        "2",
        "--groupings",
        "1,2",
        "--out",
        str(tmp_path / "runs"),
        "--json",
        str(path),
    )
    assert out.returncode == 0, out.stdout + out.stderr
    figs = json.loads(path.read_text())
    assert [(f["clock"], f["controllers_per_process"]) for f in figs] == [
        ("lockstep", 1),
        ("realtime", 1),
        ("lockstep", 2),
        ("realtime", 2),
    ]
    for f in figs:
        assert f["ok"] and f["collisions"] == 0
        assert 0 < f["first_tick_s"] < f["total_s"] and f["speed"] > 0
        assert 0 < f["latency_ms_median"] <= f["latency_ms_p99"] < 1000
        kinds = {name.split()[0] for name in f["nodes"]}
        assert {"world", "camera", "recorder", "leader", "controller", "launcher"} <= kinds
        assert all(cpu > 0 for cpu, _ in f["nodes"].values())
    # Realtime runs are paced: 2 s of sim take about 2 s.
    assert all(f["running_s"] > 1.8 for f in figs if f["clock"] == "realtime")
    # ... and watched by the stall probe.
    for f in figs:
        if f["clock"] == "realtime":
            assert (
                isinstance(f["probe_realtime"], bool)
                and math.isfinite(f["probe_max_stall_ms"])  # the probe ran and reported
                and 0 <= f["missed_ticks_in_stalls"] <= f["missed_ticks"]
            )
            assert 0 <= f["missed_ticks_in_stalls"] <= f["missed_ticks"] <= f["deadline_misses"]
    # Two followers in one process: one controller process, named by both robots.
    assert "controller f1,f2" in figs[2]["nodes"]


@pytest.mark.parametrize(
    "args, match",
    [
        (("demo", "--set", "mpc.horizn=2"), "unknown key"),
        (("demo", "/nonexistent.toml"), "cannot read config"),
        (("bench", "--horizons", "x"), "--horizons"),
        (("bench-platoon", "--ks", "0"), "--ks"),
        (("bench-platoon", "--groupings", "two"), "--groupings"),
        (("run", "--controllers-per-process", "-1"), "run.controllers_per_process"),
    ],
)
def test_bad_usage_exits_2_with_one_line(args, match):
    out = run(*args)
    assert out.returncode == 2
    assert match in out.stderr and "Traceback" not in out.stderr
