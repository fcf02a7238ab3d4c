"""``examples/learn_follower.py`` (issue 37), shortened: it trains, writes a policy, compares."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from platoon.control.policy import load_policy

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "learn_follower.py"


def test_the_learning_example_trains_writes_a_policy_and_compares_it(tmp_path):
    out = subprocess.run(
        [sys.executable, str(EXAMPLE), "--out", str(tmp_path / "p.npz"), "--generations", "2",
         "--population", "3", "--elite", "1", "--duration", "3", "--train-seeds", "0",
         "--test-seeds", "100", "--curve", str(tmp_path / "curve.png")],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert out.returncode == 0, out.stdout + out.stderr
    assert out.stdout.count("generation ") == 2 and (tmp_path / "curve.png").stat().st_size > 0
    ((W, b),) = load_policy(tmp_path / "p.npz")
    assert W.shape == (2, 16) and b.shape == (2,)
    rows = [line.split() for line in out.stdout.splitlines() if line.startswith("  ")]
    assert [r[0] for r in rows] == ["policy", "pure_pursuit", "hybrid_mpc"] and all(
        "collisions" in r for r in rows
    )
