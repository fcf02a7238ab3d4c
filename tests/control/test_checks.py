"""A user's controller that misbehaves (issue 35, item 10): found on the decision it makes,
named by robot, tick and fault, on both engines and by ``platoon check-controller``."""

from __future__ import annotations

import math
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from agents.local import LocalEngine
from platoon.commands.cli import outcome
from platoon.config import load_config
from platoon.control.checks import decide_checked, problem, synthetic
from platoon.control.protocol import Decision
from platoon.control.registry import build
from platoon.io.recording import read_recording

BAD = textwrap.dedent(
    '''
    """Controllers that fail at tick 5, each its own way."""
    import time

    import numpy as np

    from platoon.control.protocol import Decision


    class _Base:
        def __init__(self, cfg, robot, rng=None):
            self.cfg, self.robot = cfg, robot

        def decide(self, obs):
            return Decision((0.0, 0.0), 0.2, {}) if obs.tick < 5 else self.bad(obs)


    class Raises(_Base):
        def bad(self, obs):
            return 1 / 0


    class NaN(_Base):
        def bad(self, obs):
            return Decision((float("nan"), 0.0), 0.2, {})


    class BadPlan(_Base):
        def bad(self, obs):
            return Decision((0.0, 0.0), 0.2, {}, np.zeros((3, 7)))


    class Never(_Base):
        def bad(self, obs):
            while True:
                time.sleep(0.05)
    '''
)
SAYS = {
    "Raises": "decide raised ZeroDivisionError: division by zero",
    "NaN": "returned wheel speeds (nan, 0.0): not finite",
    "BadPlan": "returned a plan of shape (3, 7): expected (n, 2) or (n, 3), 1 <= n <= 2",
    "Never": "decide did not return within controller.step_timeout = 1.5 s",
}


@pytest.fixture
def badctl(tmp_path, monkeypatch):
    (tmp_path / "badctl.py").write_text(BAD)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")]))
    sys.modules.pop("badctl", None)
    return tmp_path


def test_what_is_wrong_with_a_decision_is_one_phrase():
    good = Decision((0.1, -0.2), 0.17, {}, np.zeros((2, 3)))
    assert problem(good, 2) is None and problem(Decision((0, 0), 0.1, {}), 2) is None
    for bad, says in [
        (Decision((math.inf, 0.0), 0.17, {}), "not finite"),
        (Decision((0.0,), 0.17, {}), "expected two numbers"),
        (Decision(("a", 0.0), 0.17, {}), "expected two numbers"),
        (Decision((0.0, 0.0), 0.0, {}), "d_des = 0.0: expected a finite distance > 0 m"),
        (Decision((0.0, 0.0), math.nan, {}), "expected a finite distance"),
        (Decision((0.0, 0.0), 0.17, {}, np.zeros((3, 3))), "1 <= n <= 2"),
        (Decision((0.0, 0.0), 0.17, {}, np.full((2, 2), np.nan)), "plan that is not finite"),
        (Decision((0.0, 0.0), 0.17, []), "expected a dict"),
        ((0.0, 0.0), "returned tuple, not a Decision"),
    ]:
        assert says in (problem(bad, 2) or ""), (bad, problem(bad, 2))


def test_the_shipped_controllers_answer_every_synthetic_observation_well():
    for kind in ("hybrid_mpc", "pure_pursuit"):
        radio = [f'controller.kind="{kind}"', 'platoon.topology="predecessor"']
        for cfg in (load_config(None, [f'controller.kind="{kind}"']), load_config("maneuvers", radio)):
            me = f"f{cfg.platoon.followers}"
            ctrl = build(cfg, me)
            for _, obs in synthetic(cfg, me):
                decide_checked(ctrl, obs, cfg.mpc.horizon)  # raises on a wrong answer


@pytest.mark.parametrize("kind", list(SAYS))
def test_a_misbehaving_controller_ends_a_local_run_in_one_line_naming_robot_tick_and_fault(badctl, kind):
    over = [f'robots.f2.controller.kind="badctl:{kind}"', "platoon.followers=2", "sim.duration=4.0",
            "controller.step_timeout=1.5"]  # fmt: skip
    cfg = load_config(None, over)
    t0 = time.monotonic()
    res = LocalEngine(cfg, record=badctl / "bad.mcap").run()
    took = time.monotonic() - t0
    code, line = outcome(cfg, res)
    print(f"FIGURE {kind} (local): exit {code} after {took:.2f} s: {line}")
    assert code == 1 and "\n" not in line
    assert f"node controller-f2 failed: f2's controller at tick 5 (t = 0.55 s): {SAYS[kind]}" in line
    rec = read_recording(badctl / "bad.mcap")
    assert not rec.truncated and max(c["tick"] for c in rec.topic("cmd/f2")) == 4
    assert all(math.isfinite(p["x"]) for p in rec.topic("world/f2/pose"))


def test_a_misbehaving_controller_is_braked_or_restarted_as_the_policy_says(badctl):
    base = ['robots.f1.controller.kind="badctl:NaN"', "platoon.followers=2", "sim.duration=3.0"]
    cfg = load_config(None, [*base, 'run.on_failure="brake"'])
    res = LocalEngine(cfg, record=False).run()
    code, line = outcome(cfg, res)
    assert code == 1 and "the run went on without it to its end" in line and res.done["reason"] == "duration"
    cfg = load_config(
        None, [*base, 'run.on_failure="restart"', "run.max_restarts=2", "run.restart_backoff=0.05"]
    )
    res = LocalEngine(cfg, record=False).run()
    code, line = outcome(cfg, res)
    assert code == 1 and res.restarted == ["controller-f1"] * 2 and "(restarted 2 times)" in line, line


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["Raises", "Never"])
def test_a_misbehaving_controller_ends_a_processes_run_the_same_way(badctl, kind):
    exe = str(Path(sys.executable).with_name("platoon"))
    args = [exe, "run", "--duration", "4", "--set", f'controller.kind="badctl:{kind}"',
            "--set", "controller.step_timeout=1.5", "--record", str(badctl / "p.mcap")]  # fmt: skip
    t0 = time.monotonic()
    out = subprocess.run(args, capture_output=True, text=True, timeout=120, cwd=badctl)
    print(f"FIGURE {kind} (processes): exit {out.returncode} after {time.monotonic() - t0:.2f} s")
    last = out.stderr.strip().splitlines()[-1]
    assert out.returncode == 1 and "Traceback" not in out.stderr, out.stderr
    assert f"f1's controller at tick 5 (t = 0.55 s): {SAYS[kind]}" in last, last
    assert not read_recording(badctl / "p.mcap").truncated


def test_check_controller_reports_each_wrong_answer_before_any_run(badctl):
    exe = str(Path(sys.executable).with_name("platoon"))
    for kind, code in [("hybrid_mpc", 0), ("badctl:Raises", 1), ("badctl:BadPlan", 1), ("nosuch", 2)]:
        out = subprocess.run(
            [exe, "check-controller", kind], capture_output=True, text=True, timeout=60, cwd=badctl
        )
        assert out.returncode == code, (kind, out.stdout, out.stderr)
        assert "Traceback" not in out.stderr
        if code == 1:
            assert "answers wrong" in out.stdout and SAYS[kind.split(":")[1]][:20] in out.stdout.replace(
                "\n", " "
            )
