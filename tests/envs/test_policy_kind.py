"""A trained policy as a controller kind (issue 37): the env's policy runs as a run's controller.

The policy here is made by hand (a linear map: speed by the gap error, turn by the predecessor's
side), written in the documented format; the oracle for "built from the same observation
function": the env driven by the policy's action on the env's own vector records the same
commands, byte for byte, as a run whose f3 is ``controller.kind = "policy"``.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys

import numpy as np
import pytest

from agents.local import LocalEngine
from platoon.config import ConfigError, load_config
from platoon.control.features import FEATURES
from platoon.control.policy import PolicyController, save_policy
from platoon.control.registry import check_plugins
from platoon.envs import FollowerEnv


def hand_made(path, r=0.0205, l=0.053):
    """omega = (v -+ w l / 2) / r with v = 2 * gap_error, w = 4 * pred_y (a linear policy)."""
    W = np.zeros((2, len(FEATURES)))
    gap, side = FEATURES.index("gap_error"), FEATURES.index("pred_y")
    W[:, gap] = 2.0 / r
    W[0, side], W[1, side] = -4.0 * l / 2 / r, 4.0 * l / 2 / r
    return save_policy(path, [(W, np.zeros(2))])


def test_the_envs_policy_and_the_runs_controller_are_the_same_commands(tmp_path):
    policy = hand_made(tmp_path / "p.npz")
    over = ["platoon.followers=3", "sim.duration=4.0", "sim.seed=2"]
    run_cfg = load_config(
        None, [*over, "robots.f3.controller.kind=policy", f"robots.f3.controller.policy={policy}"]
    )
    ctrl = PolicyController(run_cfg.for_robot("f3"), "f3")
    env = FollowerEnv(load_config(None, over))
    vec, info = env.reset(seed=2)
    done = False
    while not done:
        vec, _, terminated, truncated, info = env.step(ctrl.action(vec))
        done = terminated or truncated
    mine = [p for _, p in env.engine.kept.messages.raw(f"platoon/{env.engine.keys.run}/cmd/f3")]
    res = LocalEngine(run_cfg, record=False).run()
    assert res.ok and mine == [p for _, p in res.kept.messages.raw(f"platoon/{res.run}/cmd/f3")]
    assert len(mine) == round(4.0 / 0.11)


def test_a_policy_file_that_is_missing_malformed_or_of_the_wrong_shape_is_one_line(tmp_path):
    bad = tmp_path / "bad.npz"
    np.savez(bad, W0=np.zeros((2, 5)), b0=np.zeros(2))
    junk = tmp_path / "junk.npz"
    junk.write_text("not a zip")
    for path, said in ((tmp_path / "none.npz", "no such file"), (junk, "not a NumPy .npz"),
                       (bad, f"expected W0 (n, {len(FEATURES)})")):  # fmt: skip
        cfg = load_config(None, ["controller.kind=policy", f"controller.policy={path}"])
        with pytest.raises(ConfigError, match=re.escape(said)):
            check_plugins(cfg)
        out = subprocess.run(
            [sys.executable, "-m", "platoon.commands.cli", "run", "--set", "controller.kind=policy",
             "--set", f"controller.policy={path}", "--duration", "1", "--record", str(tmp_path / "x.mcap")],
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        lines = out.stderr.strip().splitlines()
        assert out.returncode == 2 and len(lines) == 1 and said in lines[0], out.stderr


def test_a_policy_runs_on_processes_is_named_in_info_and_replays_exactly(tmp_path):
    hand_made(tmp_path / "mine.npz")
    cli = [sys.executable, "-m", "platoon.commands.cli"]
    rec = tmp_path / "pol.mcap"
    run = subprocess.run(
        [*cli, "run", "--set", "platoon.followers=2", "--duration", "3",
         "--set", "robots.f2.controller.kind=policy",
         "--set", "robots.f2.controller.policy=mine.npz", "--record", str(rec)],
        capture_output=True, text=True, timeout=120, cwd=tmp_path,
    )  # fmt: skip
    assert run.returncode == 0, run.stdout + run.stderr
    info = subprocess.run([*cli, "info", str(rec)], capture_output=True, text=True, timeout=60,
                          env={**os.environ, "COLUMNS": "300"})  # fmt: skip
    assert "f2: policy (platoon" in info.stdout and str(tmp_path / "mine.npz") in info.stdout
    again = subprocess.run([*cli, "replay", str(rec)], capture_output=True, text=True, timeout=120)
    assert again.returncode == 0 and "all commands match" in again.stdout, again.stdout + again.stderr
