"""A user's own controller, outside the package: run, named in the recording, replayed, swept."""

from __future__ import annotations

import csv
import json
import math
import os
import subprocess
import sys
import textwrap

import pytest

#: Every test here starts real processes.
pytestmark = pytest.mark.slow

PROPORTIONAL = textwrap.dedent(
    """
    '''A proportional controller on the distance and the bearing to the predecessor.'''
    import math

    from platoon.control.protocol import Decision


    class Proportional:
        def __init__(self, cfg, robot, rng):
            self.p = cfg.mpc_params()

        def decide(self, obs):
            own, lead = obs.latest(obs.robot), obs.latest(obs.predecessor)
            d_des = self.p.d_safe + self.p.margin + self.p.eps
            if own is None or lead is None:
                return Decision((0.0, 0.0), d_des, {"status": "no_observation"})
            dx, dy = lead["x"] - own["x"], lead["y"] - own["y"]
            bearing = (math.atan2(dy, dx) - own["theta"] + math.pi) % (2 * math.pi) - math.pi
            v = max(0.0, min(0.08, 0.8 * (math.hypot(dx, dy) - d_des)))
            w = 1.5 * bearing
            lim = self.p.omega_max
            wheels = [(v - s * w * self.p.l / 2) / self.p.r for s in (1, -1)]
            return Decision(tuple(max(-lim, min(lim, x)) for x in wheels), d_des, {"bearing": bearing})
    """
)


def cli(*args, env, timeout=180):
    return subprocess.run(
        [sys.executable, "-m", "platoon.commands.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
    )


@pytest.fixture
def user_env(tmp_path):
    """An environment whose PYTHONPATH holds the user's module ``userp`` (and the checkout)."""
    folder = tmp_path / "user"
    folder.mkdir()
    (folder / "userp.py").write_text(PROPORTIONAL)
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(folder), env.get("PYTHONPATH", "")) if p)
    return env


def test_a_users_controller_runs_is_named_and_replays_exactly(tmp_path, user_env):
    rec = tmp_path / "user.mcap"
    kind = "controller.kind=userp:Proportional"
    out = cli("run", "--followers", "2", "--duration", "4", "--set", kind, "--record", str(rec), env=user_env)
    assert out.returncode == 0, out.stdout + out.stderr
    info = cli("info", str(rec), "--json", str(tmp_path / "info.json"), env=user_env)
    assert info.returncode == 0, info.stderr
    assert "f1: userp:Proportional (platoon " in " ".join(info.stdout.split())
    nodes = json.loads((tmp_path / "info.json").read_text())["nodes"]
    assert nodes["f2"]["kind"] == "userp:Proportional" and nodes["leader"]["kind"] == "leader:paper"
    assert "--robot f1" in nodes["f1"]["command"] and nodes["world"]["kind"] == "world"
    figures = tmp_path / "replay.json"
    again = cli("replay", str(rec), "--json", str(figures), env=user_env)
    assert again.returncode == 0, again.stdout + again.stderr
    data = json.loads(figures.read_text())
    assert data["matched"] and data["compared"] == {"f1": 36, "f2": 36} and not data["skipped"]
    # What the replay recomputes is the user's: another gain would not match.
    other = dict(user_env, PYTHONPATH=user_env["PYTHONPATH"])
    (tmp_path / "user" / "userp.py").write_text(PROPORTIONAL.replace("0.8 *", "0.7 *"))
    differs = cli("replay", str(rec), env=other)
    assert differs.returncode == 1 and "Traceback" not in differs.stdout + differs.stderr


def test_a_sweep_over_controllers_fills_results_csv(tmp_path, user_env):
    kinds = ["hybrid_mpc", "pure_pursuit", "userp:Proportional"]
    out = cli(
        "sweep",
        "paper",
        "--grid",
        f"controller.kind={json.dumps(kinds)}",
        "--seeds",
        "0-1",
        "--duration",
        "1.1",
        "-j",
        "2",
        "--out",
        str(tmp_path / "sweep"),
        env=user_env,
        timeout=400,
    )
    assert out.returncode == 0, out.stdout + out.stderr
    with open(tmp_path / "sweep" / "results.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 6 and all(r["status"] == "0" for r in rows)
    assert sorted(json.loads(r["controller.kind"]) for r in rows) == sorted(kinds * 2)
    assert {r["seed"] for r in rows} == {"0", "1"}


def test_figure_eights_from_a_csv_and_shipped_run_and_report_from_their_own_events(tmp_path):
    """The recording names the leader path that ran; the report measures from its events."""
    from agents.local import LocalEngine
    from platoon.analysis.metrics import summary
    from platoon.config import load_config
    from platoon.io.recording import read_recording

    csv = tmp_path / "eight.csv"
    rows = ["t,x,y"] + [f"{t},{0.8 - 0.35 + 0.35 * math.cos(0.08 * t / 0.35):.6f},"
                        f"{0.72 + 0.35 * math.sin(0.08 * t / 0.35):.6f}" for t in range(0, 7)]  # fmt: skip
    csv.write_text("\n".join(rows) + "\n")
    runs = {
        "csv": ['leader.profile="waypoints"', f'leader.path="{csv}"', "sim.duration=6.0"],
        "shipped": ["sim.duration=57.0"],  # the lap ends (decel_start) at 56.0 s
    }
    for name, extra in runs.items():
        over = ["platoon.followers=1", *extra]
        cfg = load_config("figure_eight", over)
        res = LocalEngine(cfg, record=tmp_path / f"{name}.mcap").run()
        assert res.ok, (name, res)
        rec = read_recording(res.recording)
        lead = rec.metadata["leader"]
        events = json.loads(lead["events"])
        metrics = summary(rec)
        assert metrics["leader"]["events"] == events
        if name == "csv":
            assert lead["profile"] == "waypoints" and events == [{"t": 6.0, "name": "path_end"}]
            assert metrics["decel_start"] is None and metrics["followers"]["f1"]["omega_overshoot"] == 0.0
        else:
            assert lead["profile"] == "figure_eight"
            assert [e["name"] for e in events] == ["lap_start", "lobe_change", "decel_start"]
            assert metrics["decel_start"] == events[-1]["t"] == pytest.approx(1.0 + 4 * math.pi * 0.35 / 0.08)
            assert metrics["followers"]["f1"]["min_gap_m"] >= cfg.mpc_params().safe_distance
