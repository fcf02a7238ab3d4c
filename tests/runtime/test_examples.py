"""The SDK examples (``examples/``), each joining a real run as its external node."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from platoon.config import load_config
from platoon.io.recording import read_recording

pytestmark = pytest.mark.slow

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


def join(run, node: str, script: str):
    """Start ``script`` as ``node`` of ``run`` with the run's credential; wait for both."""
    argv = [
        str(EXAMPLES / script),
        "--run",
        run.run_id,
        "--connect",
        run.endpoint,
        "--auth",
        str(run.credential(node)),
    ]
    return attend(run, argv)[0]


def attend(run, argv: list[str]):
    """Start ``python argv`` beside ``run``; wait for both: (the run's result, the process's stdout)."""
    proc = subprocess.Popen(
        [sys.executable, *argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        res = run.result(timeout=90)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0 and "Traceback" not in err, err
    return res, out


def test_the_external_controller_example_drives_f1_and_replay_skips_it(tmp_path, background_run):
    over = ["platoon.followers=2", "sim.duration=3.0"]
    res = join(
        background_run(over, "exctl", external=("controller-f1",)), "controller-f1", "external_controller.py"
    )
    assert res.ok, res
    rec = read_recording(res.recording)
    ticks = round(3.0 / load_config(None, over).mpc.Ts)
    assert len(rec.topic("cmd/f1")) == ticks and any(m["omega_l"] > 0 for m in rec.topic("cmd/f1"))
    diags = rec.topic("mpc/f1/diagnostics")
    assert all("d_des" in d for d in diags) and sum("bearing" in d for d in diags) > ticks // 2
    assert rec.nodes["f1"]["kind"] == "external" and rec.nodes["f2"]["kind"] == "hybrid_mpc"
    out = subprocess.run(
        [sys.executable, "-m", "platoon.commands.cli", "replay", str(res.recording)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert out.returncode == 0, out.stdout + out.stderr
    assert "f1: skipped, its controller was not platoon's own" in " ".join(out.stdout.split())
    assert "all commands match" in out.stdout and "Traceback" not in out.stdout + out.stderr
    info = subprocess.run(
        [sys.executable, "-m", "platoon.commands.cli", "info", str(res.recording)],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert "f1: external" in " ".join(info.stdout.split()), info.stdout


def test_the_external_leader_example_leads_the_run(tmp_path, background_run):
    from platoon.errors import UsageError
    from platoon.runtime.sdk import connect

    over = ["sim.duration=3.0"]
    run = background_run(over, "exlead", external=("leader",))
    # A node written for another config is told where it differs, and goes.
    with pytest.raises(UsageError, match="mpc.horizon: node 3, run 2"):
        connect("leader", run="exlead", endpoint=run.endpoint, auth=run.credential("leader"),
                expect=load_config(None, [*over, "mpc.horizon=3"]))  # fmt: skip
    res = join(run, "leader", "external_leader.py")
    assert res.ok, res
    rec = read_recording(res.recording)
    cmds = rec.topic("cmd/leader")
    assert len(cmds) == round(3.0 / load_config(None, over).mpc.Ts)
    assert cmds[-1]["omega_l"] != cmds[-1]["omega_r"]  # it turns: the slalom, not the paper
    assert rec.nodes["leader"]["kind"] == "external"
    assert "external_leader.py" in rec.nodes["leader"]["command"]


SEES = """
import sys
from platoon.runtime.sdk import connect

run, endpoint, auth = sys.argv[1:4]
seen = set()
with connect("controller-f2", run=run, endpoint=endpoint, auth=auth) as node:
    for obs in node.observations("f2"):
        seen |= {r for r, frames in obs.frames.items() if frames}
        node.command(obs, 0.0, 0.0, d_des=0.17)
print(",".join(sorted(seen)))
"""


def test_an_sdk_node_of_a_run_guarding_everything_sees_every_robot(tmp_path, background_run):
    """mpc.avoid = "all": the SDK gives an external controller every robot's frames, as platoon's."""
    over = ["platoon.followers=2", "sim.duration=1.5", "mpc.avoid=all"]
    run = background_run(over, "sees", external=("controller-f2",))
    res, out = attend(run, ["-c", SEES, run.run_id, run.endpoint, str(run.credential("controller-f2"))])
    assert res.ok and out.strip() == "f1,f2,leader"


RADIO = """
import sys
from platoon.runtime.sdk import connect

run, endpoint, auth = sys.argv[1:4]
heard = 0
with connect("controller-f2", run=run, endpoint=endpoint, auth=auth) as node:
    for obs in node.observations("f2"):
        heard += "f1" in obs.extra.get("plans", {})
        me = obs.latest("f2")
        # It stands still, and says so, over its horizon (longer plans are refused, as a
        # launched controller's are: radio/ready's size is bounded by it).
        plan = None if me is None else [[me["x"], me["y"]]] * node.config.mpc.horizon
        node.command(obs, 0.0, 0.0, d_des=0.17, plan=plan)
print(heard)
"""


def test_an_sdk_follower_hears_the_radio_and_its_plans_reach_whom_hears_it(tmp_path, background_run):
    """predecessor topology, K = 3, f2 external: it holds f1's plans; f3 uses the plans f2 sends."""
    over = ["platoon.followers=3", "platoon.topology=predecessor", "sim.duration=2.0"]
    run = background_run(over, "sdkradio", external=("controller-f2",))
    res, out = attend(run, ["-c", RADIO, run.run_id, run.endpoint, str(run.credential("controller-f2"))])
    assert res.ok, res
    rec = read_recording(res.recording)
    ticks = round(2.0 / load_config(None, over).mpc.Ts)
    assert int(out.strip()) >= ticks - 3  # f1's plans, from the first ticks' latency on
    sent = rec.topic("radio/plan/f2")
    assert len(sent) == ticks and all(p["plan"] is not None for p in sent[1:])
    f3 = rec.topic("mpc/f3/diagnostics")
    assert len(f3) == ticks and sum(d["fallback"] is False for d in f3) >= ticks - 3
    readies = [r for r in rec.topic("radio/ready") if not r.get("final")]
    assert len(readies) == ticks and readies[-1]["missing"] == 0


CHECKED = """
import sys
from platoon.errors import ControllerError
from platoon.runtime.sdk import connect

run, endpoint, auth = sys.argv[1:4]
with connect("controller-f1", run=run, endpoint=endpoint, auth=auth) as node:
    for obs in node.observations("f1"):
        if obs.tick == 3:
            for bad in (dict(d_des=-1.0), dict(d_des=0.17, plan=[[0.0, 0.0, 0.0, 0.0]])):
                try:
                    node.command(obs, 0.0, 0.0, **bad)
                except ControllerError as exc:
                    print(exc, exc.robot, exc.tick)
        node.command(obs, 0.0, 0.0, d_des=0.17)
"""


def test_an_sdk_command_is_checked_as_a_launched_controllers_decision(tmp_path, background_run):
    # Issue 35: the SDK checked only that the wheel speeds were finite.
    over = ["platoon.followers=1", "sim.duration=1.0"]
    run = background_run(over, "sdkcheck", external=("controller-f1",))
    res, out = attend(run, ["-c", CHECKED, run.run_id, run.endpoint, str(run.credential("controller-f1"))])
    assert res.ok, res
    lines = out.strip().splitlines()
    assert len(lines) == 2 and all(line.startswith("f1's command at tick 3") for line in lines), lines
    assert "d_des = -1.0" in lines[0] and "plan of shape (1, 4)" in lines[1] and lines[1].endswith("f1 3")
    cmds = read_recording(res.recording).topic("cmd/f1")  # nothing sent by the refused ones
    assert [c["tick"] for c in cmds] == list(range(round(1.0 / load_config(None, over).mpc.Ts)))


def test_the_proportional_example_steers_by_its_predecessors_plan_in_a_radio_run(tmp_path, monkeypatch):
    """examples/proportional.py (issue 36): the README's class, complete; plans read through obs.plans."""
    import os

    from platoon.analysis.metrics import summary
    from platoon.runtime.launcher import launch

    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(EXAMPLES), os.environ.get("PYTHONPATH", "")]))
    monkeypatch.syspath_prepend(str(EXAMPLES))
    base = [
        "platoon.followers=3",
        "controller.kind=proportional:Proportional",
        "sim.duration=8",
        "sim.seed=1",
    ]
    out = {}
    for name, extra in (("camera", []), ("radio", ["platoon.topology=predecessor", "radio.loss=0.3"])):
        over = [*base, *extra]
        res = launch(load_config(None, over), None, over, record=tmp_path / f"{name}.mcap")
        assert res.ok, (res.done, res.failed, res.returncodes)
        out[name] = read_recording(res.recording)
    m = summary(out["radio"])["followers"]
    for f in ("f1", "f2", "f3"):
        diags = out["radio"].topic(f"mpc/{f}/diagnostics")
        used = [d for d in diags if d.get("fallback") is False]
        assert len(used) > 0.5 * len(diags), f  # the plan steered it, the lost ones aside
        assert all(0.11 - 1e-9 <= d["plan_age"] <= 0.3 + 1e-9 for d in used)
        assert 0.0 < m[f]["fallback_share"] < 0.5 and m[f]["min_gap_m"] > 0.15
    assert out["camera"].topic("cmd/f2") != out["radio"].topic("cmd/f2")
    assert summary(out["camera"])["followers"]["f2"].get("fallback_share") is None  # no radio: none


def test_the_faults_example_brakes_on_a_dead_radio_and_a_hung_controller_drives_again(tmp_path, monkeypatch):
    """examples/faults.toml (issue 36): the faults in the header, the events, info, the report, export."""
    import os

    from platoon.analysis import plots
    from platoon.analysis.export import tables

    rec_path = tmp_path / "f.mcap"
    cli = [sys.executable, "-m", "platoon.commands.cli"]
    # Its 14 s cut to 10 (realtime: seconds of the test): both faults and the resumed drive fit.
    out = subprocess.run([*cli, "run", str(EXAMPLES / "faults.toml"), "--record", str(rec_path),
                          "--duration", "10"], capture_output=True, text=True, timeout=120)  # fmt: skip
    assert out.returncode == 1, out.stdout + out.stderr  # under brake a node that died fails the run
    assert (
        "fault: hang of controller-f2 at 4 s for 3 s" in out.stderr
        and "fault: kill of radio at 8 s" in out.stderr
    )
    assert "node radio died; the run went on without it to its end" in out.stderr
    rec = read_recording(rec_path)
    faults = rec.topic("control/fault")
    assert [(f["fault"], f["node"]) for f in faults] == [("hang", "controller-f2"), ("kill", "radio")]
    brakes = [e for e in rec.topic("world/events") if e["kind"] == "watchdog_brake"]
    assert brakes and brakes[0]["robots"] == ["f2"] and 4.0 < brakes[0]["t"] < 7.5
    late = [m for m in rec.topic("cmd/f2") if m["t"] > 7.5]  # resumed: it commands again
    assert len(late) > 20  # 2.5 s of it
    diags = rec.topic("mpc/f3/diagnostics")
    assert all(d["fallback"] for d in diags if d["t"] > 8.5)  # no radio: every tick falls back
    info = subprocess.run([*cli, "info", str(rec_path)], capture_output=True, text=True, timeout=60,
                          env={**os.environ, "COLUMNS": "300"})  # fmt: skip
    reached = info.stdout.split("sim reached:")[1].splitlines()[0]
    assert "faults: hang of controller-f2 at t = 4.07 s" in info.stdout and "(duration)" in reached, reached
    events = tables(rec)["events"]
    assert {"fault:hang", "fault:kill"} <= set(events["kind"])
    figures = {}
    monkeypatch.setattr(plots._Sheet, "save", lambda sheet, fig, name: figures.setdefault(name, fig))
    plots.write_figures(rec, tmp_path, decel_start=None)
    labels = {line.get_label() for line in figures["f2_input.png"].axes[0].get_lines()}
    assert {"fault: hang of controller-f2", "fault: kill of radio"} <= labels and "plans.png" in figures
