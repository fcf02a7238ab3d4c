"""Faults the supervisor must survive or report: restarts, brakes, hangs, early exits, bad commands.

Faults are injected into a run's real processes by the ``faults`` fixture (tests/conftest.py: a
``sitecustomize`` on the nodes' path, no hook in the package), each at a tick the run reports.
"""

from __future__ import annotations

import math
import signal
import threading
import time
from pathlib import Path

import pytest

from platoon.analysis.metrics import read_summary, summary
from platoon.config import load_config
from platoon.io.recording import read_recording
from platoon.runtime.launcher import launch
from platoon.runtime.paths import RunPaths

pytestmark = pytest.mark.slow


def test_a_restarted_leader_is_the_leader_and_the_viewer_keeps_serving(
    tmp_path, faults, watch_foxglove, command_lines
):
    over = ['run.on_failure="restart"', "platoon.followers=1", "sim.duration=8.0"]
    cfg = load_config(None, over)
    kill = faults.At("leader", signal.SIGKILL, 20, cfg.mpc.Ts)
    urls: list[str] = []
    seen: dict = {}
    watchers: list[threading.Thread] = []

    def viewer(url: str) -> None:
        urls.append(url)

        def watch() -> None:  # the leader's ground truth, served after the restart
            def after_restart(s) -> bool:
                poses = s["messages"].get(f"platoon/{res_id}/world/leader/pose", [])
                return kill.sent_t is not None and any(ns > (kill.sent_t + 1.0) * 1e9 for ns, _ in poses)

            seen.update(watch_foxglove(url, 60.0, until=after_restart))

        watchers.append(threading.Thread(target=watch, daemon=True))
        watchers[-1].start()

    res_id = "leader-restart"
    res = launch(
        cfg,
        None,
        over,
        record=tmp_path / "r.mcap",
        run_id=res_id,
        foxglove="127.0.0.1:0",
        on_viewer=viewer,
        on_spawn=kill.spawn,
        on_tick=kill.tick,
    )
    assert kill.sent is not None
    assert res.ok and res.restarted == ["leader"], (res.done, res.returncodes)
    assert len(urls) == 1  # one viewer, started once
    watchers[0].join(timeout=30)
    rec = read_recording(res.recording)
    ticks = [c["tick"] for c in rec.topic("cmd/leader")]
    assert ticks == list(range(round(8.0 / cfg.mpc.Ts)))  # every tick, the ones after the restart too
    poses = seen["messages"][f"platoon/{res_id}/world/leader/pose"]
    assert max(ns for ns, _ in poses) > (kill.sent_t + 1.0) * 1e9  # the viewer still served
    assert not command_lines(res_id)


def test_a_node_that_crashes_at_start_up_ends_the_run_after_its_restarts(tmp_path, faults, command_lines):
    faults.crash("controller-f1")
    over = ['run.on_failure="restart"', "platoon.followers=2", "run.max_restarts=3"]
    cfg = load_config(None, over)
    res = launch(cfg, None, over, record=tmp_path / "crash.mcap", run_id="crashing")
    assert res.failed == ["controller-f1"] and not res.ok
    assert res.restarted == ["controller-f1"] * 3
    assert res.done["reason"] == "stopped: node controller-f1 died (restarted 3 times)"
    backoffs = sum(cfg.run.restart_backoff * 2**k for k in range(3))
    print(f"FIGURE start-up crash: run over in {res.wall_time:.2f} s (backoffs {backoffs:.1f} s)")
    assert res.wall_time <= backoffs + 5.0
    assert not command_lines("crashing") and not (tmp_path / "crash.auth").exists()


def test_a_controller_group_restarts_as_a_group(tmp_path, faults):
    over = [
        'run.on_failure="restart"',
        "platoon.followers=2",
        "run.controllers_per_process=2",
        "sim.duration=15.0",
    ]
    cfg = load_config(None, over)
    kill = faults.At("controller-f1", signal.SIGKILL, 30, cfg.mpc.Ts)
    res = launch(cfg, None, over, record=tmp_path / "g.mcap", on_spawn=kill.spawn, on_tick=kill.tick)
    assert res.ok and res.restarted == ["controller-f1", "controller-f2"], res.done
    logs = sorted(p.name for p in (tmp_path / "g.logs").glob("controller*.log"))
    assert logs == ["controllers-f1-f2.log"]  # one process for the group, before and after
    text = (tmp_path / "g.logs" / "controllers-f1-f2.log").read_text()
    assert text.count("controller node of run") == 2  # started, then restarted (the log appended)
    rec = read_recording(res.recording)
    for robot in ("f1", "f2"):
        # No tick lost (the group may have answered the tick it was killed in once before).
        assert set(c["tick"] for c in rec.topic(f"cmd/{robot}")) == set(range(round(15.0 / cfg.mpc.Ts)))


def test_a_node_that_exits_0_before_the_end_is_a_failure(tmp_path, faults):
    over = ["platoon.followers=2", "sim.duration=20.0"]
    cfg = load_config(None, over)
    quit_ = faults.At("controller-f2", signal.SIGUSR2, 20, cfg.mpc.Ts)
    res = launch(cfg, None, over, record=tmp_path / "q.mcap", on_spawn=quit_.spawn, on_tick=quit_.tick)
    assert quit_.sent is not None and res.returncodes["controller-f2"] == 0
    assert res.failed == ["controller-f2"] and not res.ok
    assert res.done["reason"] == "stopped: node controller-f2 died"


def test_lockstep_brake_goes_on_to_the_end_and_the_braked_robot_stands(tmp_path, faults):
    # One controller per process: the one killed is f2's alone.
    over = [
        'run.on_failure="brake"',
        "platoon.followers=3",
        "sim.duration=20.0",
        "run.controllers_per_process=1",
    ]
    cfg = load_config(None, over)
    kill = faults.At("controller-f2", signal.SIGKILL, 40, cfg.mpc.Ts)  # the leader is driving then
    res = launch(cfg, None, over, record=tmp_path / "b.mcap", on_spawn=kill.spawn, on_tick=kill.tick)
    assert res.done["reason"] == "duration" and res.ticks == round(20.0 / cfg.mpc.Ts)
    assert res.failed == ["controller-f2"] and not res.ok  # the CLI exits 1 naming it
    rec = read_recording(res.recording)
    brake = [e for e in rec.topic("world/events") if e["kind"] == "brake"]
    assert [e["robots"] for e in brake] == [["f2"]]
    t_brake = brake[0]["t"]
    f2 = [p for p in rec.topic("world/f2/pose") if p["t"] >= t_brake + cfg.mpc.Ts]
    assert f2 and max(math.dist((p["x"], p["y"]), (f2[-1]["x"], f2[-1]["y"])) for p in f2) < 1e-9
    # The robot behind keeps d_safe from the one that stands, in ground truth; nobody collides.
    f3 = {p["t"]: p for p in rec.topic("world/f3/pose")}
    gaps = [math.dist((p["x"], p["y"]), (f3[p["t"]]["x"], f3[p["t"]]["y"])) for p in f2 if p["t"] in f3]
    print(f"FIGURE lockstep brake: f3 to the braked f2 at least {min(gaps):.4f} m")
    assert min(gaps) >= cfg.mpc.d_safe
    assert all(m["collisions"] == 0 for m in summary(rec)["followers"].values())


@pytest.mark.parametrize("node", ["camera", "recorder"])
def test_a_stopped_node_stalls_the_run_and_is_named(tmp_path, faults, node, command_lines):
    # The world's own command timeout set long, so the launcher's stall watchdog must see it.
    over = ["platoon.followers=2", "sim.duration=60.0", "run.cmd_timeout=60.0", "run.stall_timeout=3.0"]
    cfg = load_config(None, over)
    stop = faults.At(node, signal.SIGSTOP, 20, cfg.mpc.Ts)
    run_id = f"stalled-{node}"
    held = RunPaths(tmp_path / "s.mcap").summary  # an earlier run's, of this id: never taken for this one's
    held.parent.mkdir()
    held.write_text('{"followers": {"f1": {}}}')
    res = launch(
        cfg,
        None,
        over,
        record=tmp_path / "s.mcap",
        run_id=run_id,
        on_spawn=stop.spawn,
        on_tick=stop.tick,
        summarize=True,
    )
    took = time.monotonic() - stop.sent
    print(f"FIGURE stall: {node} stopped, the run over {took:.1f} s later ({res.done})")
    assert res.failed == [node], (res.done, res.returncodes)
    assert not res.ok and took < cfg.run.stall_timeout + 12.0  # + the world's stop, + ending a stopped node
    assert not command_lines(run_id) and not (tmp_path / "s.auth").exists()
    rec = read_recording(tmp_path / "s.mcap")
    assert rec.topic("cmd/f1")  # finished or truncated, readable up to the fault
    # A recorder ended before the run's end wrote no summary (the command reads the file); one
    # that saw the end wrote what its file reads back.
    assert (
        (read_summary(held) is None)
        if node == "recorder"
        else (repr(read_summary(held)) == repr(summary(rec)))
    )


def test_the_world_clips_commands_to_the_wheel_limit(background_run):
    from platoon.io.auth import read_credential
    from platoon.io.bus import ZenohBus
    from platoon.io.messages import Keys, encode, parse

    over = ["platoon.followers=1", "sim.duration=3.0"]
    cfg = load_config(None, over)
    run = background_run(over, "too-fast", external=("controller-f1",))
    endpoint, cred = run.endpoint, run.credential("controller-f1")
    keys = Keys("too-fast")
    try:
        with ZenohBus(endpoint, "controller-f1", keys, auth=read_credential(cred, "controller-f1")) as bus:
            ready = bus.subscribe(keys.camera_ready)
            bus.ready()
            while True:  # a rogue controller: 50 rad/s on both wheels, every tick
                msg = parse(ready.recv()[1], "ready")
                if msg is None:
                    continue
                if msg.get("final"):
                    break
                bus.put(
                    keys.cmd("f1"),
                    encode({"t": msg["t"], "tick": msg["tick"], "omega_l": 50.0, "omega_r": 50.0}),
                )
    finally:
        res = run.result()
    ticks = round(3.0 / cfg.mpc.Ts)
    assert res.ok and res.done["saturated_commands"] == ticks
    rec = read_recording(res.recording)
    # Straight ahead at the limit from the first command (ticks 1 to 5, before it reaches the leader).
    poses = {round(p["t"], 6): p for p in rec.topic("world/f1/pose")}
    a, b = poses[round(1 * cfg.mpc.Ts, 6)], poses[round(5 * cfg.mpc.Ts, 6)]
    speed = math.dist((a["x"], a["y"]), (b["x"], b["y"])) / (b["t"] - a["t"])
    limit = cfg.robot.r * cfg.robot.omega_max  # r/2 (omega_L + omega_R) at the limit
    assert speed == pytest.approx(limit, rel=1e-3)
    assert summary(rec)["followers"]["f1"]["saturated_commands"] == ticks


def test_a_node_with_another_config_is_refused_and_one_with_none_takes_the_runs(tmp_path, background_run):
    import subprocess
    import sys

    from platoon.analysis.replay import replay

    run = background_run(["platoon.followers=2", "sim.duration=3.0"], "agree", external=("controller-f2",))
    endpoint, cred = run.endpoint, run.credential("controller-f2")
    node = [
        sys.executable,
        "-m",
        "platoon.commands.cli",
        "node",
        "controller",
        "--run",
        "agree",
        "--robot",
        "f2",
    ]
    node += ["--connect", endpoint, "--auth", str(cred)]
    try:
        other = subprocess.run(
            [*node, "--set", "platoon.followers=2", "--set", "mpc.horizon=1"],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert other.returncode == 2, other.stderr
        (line,) = other.stderr.strip().splitlines()  # one line, naming what differs
        assert "mpc.horizon: node 1, run 2" in line and "Traceback" not in other.stderr, line
        adopting = subprocess.run(node, capture_output=True, text=True, timeout=120)  # no --config, no --set
        assert adopting.returncode == 0, adopting.stderr
    finally:
        res = run.result()
    assert res.ok, res.done
    check = replay(read_recording(tmp_path / "agree.mcap"))
    assert check.matched and check.compared == {"f1": 27, "f2": 27} and max(check.max_error.values()) == 0.0


def test_an_error_as_a_run_or_a_player_starts_leaves_nothing_behind(tmp_path, command_lines):
    from platoon.io.bus import free_port, open_router
    from platoon.io.player import play

    def boom(endpoint: str) -> None:
        raise RuntimeError("boom")

    over = ["sim.duration=2.0"]
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with pytest.raises(RuntimeError, match="boom"):
        launch(
            load_config(None, over), None, over, record=tmp_path / "e.mcap", listen=endpoint, on_router=boom
        )
    assert not (tmp_path / "e.auth").exists() and not command_lines(str(tmp_path))
    open_router(endpoint).close()  # the port is free again: the run's router was closed
    golden = sorted((Path(__file__).resolve().parents[2] / "recordings" / "golden").glob("*.mcap"))[0]
    with pytest.raises(RuntimeError, match="boom"):
        play(read_recording(golden), listen=endpoint, announce=boom, settle=0.0)
    open_router(endpoint).close()  # and the player's


# ---------------------------------------------------------------- faults in the scenario (issue 36)


def _scenario(tmp_path, over, run_id):
    from platoon.runtime.supervisor import outcome

    cfg = load_config(None, over)
    res = launch(cfg, None, over, record=tmp_path / f"{run_id}.mcap", run_id=run_id)
    rec = read_recording(res.recording)
    return cfg, res, rec, outcome(cfg, res)


@pytest.mark.parametrize("kind", ["kill", "exit1", "exit0"])
def test_a_scenarios_kill_or_exit_ends_the_node_at_its_time_and_is_recorded(tmp_path, kind):
    over = ["platoon.followers=2", "sim.duration=4.0", "run.controllers_per_process=1",
            f'faults=[{{node="controller-f2",kind="{kind}",at=1.5}}]']  # fmt: skip
    cfg, res, rec, (code, line) = _scenario(tmp_path, over, f"sc-{kind}")
    assert code == 1 and "controller-f2" in line, line  # on_failure = "stop"
    (fault,) = rec.topic("control/fault")
    assert fault["fault"] == kind and fault["node"] == "controller-f2" and fault["injected"] is True
    assert fault["t"] == pytest.approx(14 * cfg.mpc.Ts)  # the first tick at or past 1.5 s
    assert (
        1.5 <= res.done["t"] < cfg.sim_end
        and res.figures(cfg, summary(rec))["sim_reached_s"] == res.done["t"]
    )
    assert res.returncodes["controller-f2"] == {"kill": -9, "exit1": 1, "exit0": 0}[kind]


def test_a_scenarios_hang_holds_a_node_for_its_seconds_and_the_lockstep_run_goes_on(tmp_path):
    over = [
        "platoon.followers=1",
        "sim.duration=3.0",
        'faults=[{node="controller-f1",kind="hang",at=1.0,arg=1.5}]',
    ]
    cfg, res, rec, (code, line) = _scenario(tmp_path, over, "sc-hang")
    assert code == 0 and res.ok, line  # resumed: in lockstep sim time did not pass meanwhile
    (fault,) = rec.topic("control/fault")
    assert fault["fault"] == "hang" and fault["arg"] == 1.5
    assert res.running_s > 1.5 and len(rec.topic("cmd/f1")) == round(3.0 / cfg.mpc.Ts)


def test_a_scenarios_drop_loses_the_nodes_messages_in_its_span_only(tmp_path):
    over = ["platoon.followers=1", "sim.duration=3.0", 'run.clock="realtime"',
            'faults=[{node="controller-f1",kind="drop",at=1.0,arg=1.0,until=2.0}]']  # fmt: skip
    cfg, res, rec, (code, line) = _scenario(tmp_path, over, "sc-drop")
    assert code == 0 and res.unrecorded == {}, line  # what was dropped was never sent
    ts = [m["t"] for m in rec.topic("cmd/f1")]
    assert (
        not [t for t in ts if 1.0 - 1e-9 <= t < 2.0 - 1e-9]
        and any(t >= 2.0 for t in ts)
        and any(t < 1.0 for t in ts)
    )
    missed = {tick for tick, robots in res.done["missed"] if "f1" in robots}
    assert {round(t / cfg.mpc.Ts) for t in (1.1, 1.5, 1.98)} <= missed
    assert rec.topic("control/fault")[0]["until"] == 2.0


def test_a_scenarios_delay_holds_the_nodes_messages_and_the_world_misses_them(tmp_path):
    over = ["platoon.followers=1", "sim.duration=3.0", 'run.clock="realtime"',
            'faults=[{node="controller-f1",kind="delay",at=1.0,arg=0.3,until=1.5}]']  # fmt: skip
    cfg, res, rec, (code, line) = _scenario(tmp_path, over, "sc-delay")
    assert code == 0 and res.unrecorded == {}, line
    ticks = round(3.0 / cfg.mpc.Ts)
    assert len(rec.topic("cmd/f1")) == ticks  # every command recorded, the held ones late
    missed = {tick for tick, robots in res.done["missed"] if "f1" in robots}
    assert {10, 11, 12, 13} <= missed and not [m for m in missed if m < 9 or m > 16]
