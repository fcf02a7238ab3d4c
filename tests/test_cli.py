import json
import subprocess
import sys

import pytest


def run(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "platoon.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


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


@pytest.mark.parametrize("args, match", [
    (("demo", "--set", "mpc.horizn=2"), "unknown key"),
    (("demo", "/nonexistent.toml"), "cannot read config"),
    (("bench", "--horizons", "x"), "--horizons"),
])
def test_bad_usage_exits_2_with_one_line(args, match):
    out = run(*args)
    assert out.returncode == 2
    assert match in out.stderr and "Traceback" not in out.stderr
