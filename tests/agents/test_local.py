"""The one-process engine: its scheduler, its bus's checks, faults, hangs, signals and driving.

A user's controller that fails (raises, hangs in Python, hangs in C) is written into a module of
the test's own; every run is real (the same nodes as on the processes engine).
"""

from __future__ import annotations

import itertools
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from agents.local import LocalEngine
from platoon.analysis.identity import run_channels
from platoon.config import load_config
from platoon.control.registry import build
from platoon.errors import UsageError
from platoon.io.graph import run_graph
from platoon.io.messages import Keys, encode
from platoon.io.recording import read_recording
from platoon.runtime.local import Hub, LocalRouter, UndeclaredKey
from platoon.runtime.supervisor import outcome

FAULTY = """
import os, re, time
from platoon.control.protocol import Decision
from platoon.control.registry import build

#: how many controllers of this module were built in this process (a restart builds another)
BUILT = []

if WHAT == "numba":
    import numba

    @numba.njit(nogil=True)
    def SPIN(n):
        x = 0
        for i in range(n):
            x = (x * 1103515245 + 12345 + i) & 0x7FFFFFFF
        return x


class Faulty:
    '''The hybrid MPC, but follower f2 does WHAT at tick 5 (the first one built, or all: ALWAYS).'''

    def __init__(self, cfg, robot, rng):
        if robot == "f2" and WHAT in ("slow_build", "stuck_build"):  # its build, not a decide
            time.sleep(1.5 if WHAT == "slow_build" else 1000)
        self.robot, self.mpc = robot, build(cfg.replace("controller.kind", "hybrid_mpc"), robot)
        self.first = robot != "f2" or not BUILT
        if robot == "f2":
            BUILT.append(self)

    def decide(self, obs):
        if self.robot == "f2" and obs.tick == 5 and (self.first or ALWAYS):
            if WHAT == "raise":
                raise RuntimeError("a bug in the user's controller")
            if WHAT == "sleep":
                time.sleep(1000)
            if WHAT == "regex":  # stuck in C, the interpreter held: nothing in Python runs
                re.match(r"(a+)+$", "a" * 64 + "b")
            if WHAT == "numba":  # stuck in C, the interpreter let go: no exception, no signal
                SPIN(10**13)
        if self.robot == "f1" and obs.tick == 20 and WHAT == "mark":
            open(os.environ["PLATOON_TEST_MARK"], "w").close()
        return self.mpc.decide(obs)
"""


def faulty(path, what: str, always: bool = False) -> str:
    """A controller module doing ``what`` at f2's tick 5 (a module of its own name); returns its kind."""
    name = f"faulty_{what}_{int(always)}_{next(_MODULES)}"
    (path / f"{name}.py").write_text(FAULTY.replace("WHAT", repr(what)).replace("ALWAYS", str(always)))
    return f"{name}:Faulty"


_MODULES = itertools.count()


@pytest.fixture
def plugins(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(tmp_path))
    return tmp_path


# ---------------------------------------------------------------- the bus and the hub
def test_a_node_may_put_take_and_serve_only_what_its_node_declares():
    cfg = load_config(None, ["platoon.followers=2"])
    graph = run_graph(cfg, Keys("r"))
    router = LocalRouter(Hub(), graph)
    camera, keys = router.bus("camera"), graph.keys
    camera.put(keys.camera_ready, b"{}")  # its own
    with pytest.raises(UndeclaredKey, match="camera put on platoon/r/cmd/f1"):
        camera.put(keys.cmd("f1"), b"{}")
    with pytest.raises(UndeclaredKey, match="subscribes to"):
        camera.subscribe(keys.cmd("*"))
    with pytest.raises(UndeclaredKey, match="serves"):
        camera.serve_latest(keys.clock)
    with pytest.raises(UndeclaredKey):  # no radio in this run: nobody's plan key
        router.bus("controller-f1").put(keys.plan("f1"), b"{}")
    router.bus("launcher").put(keys.stop, b"{}")  # the launcher's own key
    with pytest.raises(UndeclaredKey):
        router.bus("launcher").put(keys.cmd("f1"), b"{}")


def test_tasks_run_in_turn_and_a_timeout_ends_only_when_nothing_else_can_run():
    hub = Hub()
    router = LocalRouter(hub, run_graph(load_config(), Keys("r")))
    said: list[str] = []
    inbox = router.bus("world").inbox(Keys("r").stop)

    def waiter():
        said.append("waits")
        t0 = time.monotonic()
        said.append(f"got {inbox.get(0.2)}")  # nothing ever comes: it times out, after 0.2 s
        said.append(f"waited {time.monotonic() - t0 >= 0.2}")

    def talker(n):
        for i in range(n):
            said.append(f"talker{n} {i}")
            hub.idle()  # gives way until nothing else can run

    for task in (waiter, lambda: talker(2), lambda: talker(1)):
        hub.spawn(task.__name__, task)
    assert hub.run() == ("idle", None, None)
    # An idle task runs when nothing else can go on; a waiter with a deadline still can.
    assert said == ["waits", "talker2 0", "talker1 0", "got None", "waited True", "talker2 1"]
    assert all(t.done and t.error is None for t in hub.tasks)


# ---------------------------------------------------------------- faults
def _run(cfg, tmp_path, **kwargs):
    res = LocalEngine(cfg, record=tmp_path / "f.mcap", **kwargs).run()
    return res, read_recording(tmp_path / "f.mcap")


@pytest.mark.parametrize("what", ["raise", "sleep"])
def test_a_failing_controller_stops_the_run_naming_it(plugins, tmp_path, what):
    over = ["platoon.followers=2", "sim.duration=3", f"controller.kind={faulty(plugins, what)}",
            "run.stall_timeout=1", "controller.step_timeout=1"]  # fmt: skip
    t0 = time.monotonic()
    res, rec = _run(load_config(None, over), tmp_path)
    code, line = outcome(load_config(None, over), res)
    hung = "did not return within controller.step_timeout = 1 s" in line
    assert code == 1 and "f2's controller at tick 5" in line and hung == (what == "sleep"), line
    assert time.monotonic() - t0 < 10
    assert not rec.truncated and rec.topic("world/done")[0]["reason"].startswith(
        "stopped: node controller-f2"
    )
    assert [e["kind"] for e in rec.topic("world/events")] == ["stop"]  # every robot braked
    assert max(c["tick"] for c in rec.topic("cmd/f1")) == 5  # the tick it failed at went no further


def test_brake_stands_the_failed_robot_and_the_run_goes_on(plugins, tmp_path):
    over = ["platoon.followers=2", "sim.duration=2.2", f"controller.kind={faulty(plugins, 'raise')}",
            'run.on_failure="brake"']  # fmt: skip
    res, rec = _run(load_config(None, over), tmp_path)
    code, line = outcome(load_config(None, over), res)
    assert code == 1 and "controller-f2" in line and res.done["reason"] == "duration", line
    (brake,) = [e for e in rec.topic("world/events") if e["kind"] == "brake"]
    assert brake["robots"] == ["f2"]
    after = [p for p in rec.topic("world/f2/pose") if p["t"] > brake["t"] + 1e-9]
    assert len(after) > 10 and len({(p["x"], p["y"]) for p in after}) == 1  # it stands
    assert max(c["tick"] for c in rec.topic("cmd/f1")) == 19  # f1 went on to the end


def test_a_controllers_build_has_the_start_up_time_not_a_steps(plugins, tmp_path):
    """Building a controller is its start-up: past controller.step_timeout and run.stall_timeout
    it is no fault (a node process has run.startup_timeout to join); past run.startup_timeout it is."""
    base = ["platoon.followers=2", "sim.duration=1.1", "run.stall_timeout=1", "controller.step_timeout=1"]
    over = [*base, f"controller.kind={faulty(plugins, 'slow_build')}"]
    res, rec = _run(load_config(None, over), tmp_path)
    assert outcome(load_config(None, over), res) == (0, "") and not res.restarted
    ticks = [c["tick"] for c in rec.topic("cmd/f2")]
    assert ticks == [c["tick"] for c in rec.topic("cmd/f1")] == list(range(10))  # every tick, from 0
    over = [*base, f"controller.kind={faulty(plugins, 'stuck_build')}", "run.startup_timeout=2"]
    t0 = time.monotonic()
    res, _ = _run(load_config(None, over), tmp_path / "stuck")
    code, line = outcome(load_config(None, over), res)
    # As a node process that never joins: named, with its start-up time.
    assert code == 1 and line.startswith("controller-f2 did not join within 2 s; logs in"), line
    assert time.monotonic() - t0 < 10


@pytest.mark.parametrize("what", ["raise", "sleep"])
def test_restart_builds_the_node_again_and_the_run_completes(plugins, tmp_path, what):
    over = ["platoon.followers=2", "sim.duration=2.2", f"controller.kind={faulty(plugins, what)}",
            'run.on_failure="restart"', "run.stall_timeout=1", "controller.step_timeout=1"]  # fmt: skip
    res, rec = _run(load_config(None, over), tmp_path)
    assert outcome(load_config(None, over), res) == (0, "") and res.restarted == ["controller-f2"]
    ticks = sorted(c["tick"] for c in rec.topic("cmd/f2"))
    assert ticks == list(range(20))  # the restarted node answered the tick it had failed at


def test_restarts_are_counted_and_a_node_that_keeps_failing_stops_the_run(plugins, tmp_path):
    over = ["platoon.followers=2", "sim.duration=2.2", f"controller.kind={faulty(plugins, 'raise', True)}",
            'run.on_failure="restart"', "run.max_restarts=2"]  # fmt: skip
    res, _ = _run(load_config(None, over), tmp_path)
    code, line = outcome(load_config(None, over), res)
    assert code == 1 and "restarted 2 times" in line and res.restarted == ["controller-f2"] * 2, line


def _cli(args, env, **kwargs):
    return subprocess.Popen(
        [sys.executable, "-m", "platoon.commands.cli", "run", "--engine", "local", *args],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, start_new_session=True, **kwargs,
    )  # fmt: skip


def _stuck(plugins, tmp_path, what):
    """Run f2's controller stuck in C at tick 5 (``run.stall_timeout`` 1 s): the process and its seconds."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(plugins), os.environ.get("PYTHONPATH", "")])}
    kind = faulty(plugins, what)
    args = ["--followers", "2", "--duration", "5", "--record", str(tmp_path / "c.mcap"),
            "--set", f"controller.kind={kind}", "--set", "run.stall_timeout=1",
            "--set", "controller.step_timeout=1"]  # fmt: skip
    t0 = time.monotonic()
    proc = _cli(args, env)
    try:
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    return proc.returncode, err, time.monotonic() - t0


@pytest.mark.slow
def test_a_node_stuck_in_c_is_abandoned_and_the_recording_finished(plugins, tmp_path):
    """A call in C that lets go of the interpreter: the watchdog finishes the recording, exit 1."""
    code, err, took = _stuck(plugins, tmp_path, "numba")
    assert code == 1 and "controller-f2 hung" in err.strip().splitlines()[-1], err
    assert took < 30
    rec = read_recording(tmp_path / "c.mcap")
    assert not rec.truncated and "controller-f2 hung" in rec.topic("world/done")[0]["reason"]


@pytest.mark.slow
def test_a_node_stuck_in_c_holding_the_interpreter_ends_the_process(plugins, tmp_path):
    """Nothing of Python runs: faulthandler's own thread writes the stacks to the run's log, exit 1."""
    code, _, took = _stuck(plugins, tmp_path, "regex")
    assert code == 1 and took < 30
    log = (tmp_path / "c.logs" / "local.log").read_text()
    assert "Thread" in log and "decide" in log and "faulty_regex" in log  # where it was stuck


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_stops_the_run_its_recording_finished(plugins, tmp_path, sig):
    mark = tmp_path / "tick20"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(plugins), os.environ.get("PYTHONPATH", "")]),
           "PLATOON_TEST_MARK": str(mark)}  # fmt: skip
    args = ["--followers", "2", "--duration", "600", "--record", str(tmp_path / "s.mcap"),
            "--set", f"controller.kind={faulty(plugins, 'mark')}"]  # fmt: skip
    proc = _cli(args, env)
    try:
        deadline = time.monotonic() + 60
        while not mark.exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)  # the run's own event: f1's tick 20
        assert mark.exists(), proc.communicate()
        t0 = time.monotonic()
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=30)
        took = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 130 and "interrupted" in err, err
    assert took < 5
    rec = read_recording(tmp_path / "s.mcap")
    assert not rec.truncated and rec.topic("world/done")[0]["reason"] == "stopped: interrupted"
    assert not (tmp_path / "s.logs" / "summary.json").exists()  # no table for it: no summary made


def test_a_time_limit_stops_the_run_as_a_stop_would(tmp_path):
    cfg = load_config(None, ["sim.duration=600"])
    res = LocalEngine(cfg, record=False, timeout=0.5).run()
    assert res.timed_out and outcome(cfg, res)[0] == 124
    assert res.done["reason"] == "stopped: no result within 0.5 s" and 0 < res.ticks < 5455


def test_what_one_process_cannot_run_is_refused_in_one_line():
    with pytest.raises(UsageError, match='run.clock = "realtime" needs run.engine = "processes"'):
        LocalEngine(load_config(None, ['run.clock="realtime"']))
    with pytest.raises(UsageError, match=r"run.ros2 \(--ros2\) needs run.engine = \"processes\""):
        LocalEngine(load_config(None, ["run.ros2=0"]))


# ---------------------------------------------------------------- driven tick by tick
def test_a_driven_follower_given_its_own_controllers_decisions_is_the_free_run(tmp_path):
    """The hook hands over the observation the node would give; the same decisions, the same run."""
    cfg = load_config(None, ["platoon.followers=3", "sim.duration=4", "sim.seed=2",
                             "platoon.topology=predecessor"])  # fmt: skip
    free = LocalEngine(cfg, record=False).run()
    engine = LocalEngine(cfg, drive="f2", record=False)
    for _ in range(2):  # reset, and reset again: the same episode each time
        ctrl, steps = build(cfg, "f2"), 0
        obs = engine.reset()
        while obs is not None:
            assert obs.robot == "f2" and obs.tick == steps and obs.predecessor == "f1"
            obs, steps = engine.step(ctrl.decide(obs)), steps + 1
        assert steps == round(4 / 0.11) and engine.result.ok
        assert run_channels(engine.result.kept) == run_channels(free.kept)
    with pytest.raises(RuntimeError):
        engine.step(None)  # the run is over
    with pytest.raises(ValueError, match="not a follower"):
        LocalEngine(cfg, drive="f9")
    other = engine.reset(seed=3)  # another seed: another run (the camera's noise differs)
    assert other is not None and other.tick == 0
    engine.close()


def test_an_answer_that_is_not_a_decision_fails_the_driven_node(tmp_path):
    engine = LocalEngine(load_config(None, ["sim.duration=2"]), drive="f1", record=False)
    assert engine.reset() is not None
    assert engine.step(encode({"omega": [0, 0]})) is None  # not a Decision: f1's node failed
    assert engine.result.failed == ["controller-f1"] and not engine.result.ok


def test_a_tick_of_frames_over_the_message_limit_goes_in_several_messages(tmp_path):
    # Issue 35 (validation by construction): K = 20 at camera.fps = 300 makes a tick's camera/poses
    # about 80 KB, over the 64 KiB limit: it was dropped as unreadable by every reader, so the
    # controllers saw no frame and the recording had none.  The camera now splits it.
    from agents.camera import fitted
    from platoon.io.messages import MAX_PAYLOAD, poses_payload

    frames = [b'{"robot":"f1","t":0.1,"theta":0.0,"x":0.1,"y":0.2}'] * 3000
    parts = fitted(0.11, frames)
    assert len(parts) > 1 and all(len(p) <= MAX_PAYLOAD for p in parts)
    assert fitted(0.11, frames[:10]) == [poses_payload(0.11, frames[:10])] and fitted(0.11, []) == []
    over = ["platoon.followers=20", "camera.fps=300", "sim.duration=2.2"]
    res = LocalEngine(load_config("long_chain", over), record=tmp_path / "fps.mcap").run()
    assert res.ok, res
    rec = read_recording(tmp_path / "fps.mcap")
    last = [r for r in rec.topic("camera/ready") if not r.get("final")][-1]
    assert sum(len(rec.topic(f"camera/{n}/pose")) for n in last["sent"]) == sum(last["sent"].values())
    stale = [d for d in rec.topic("mpc/f20/diagnostics") if d.get("status") in ("stale", "no_observation")]
    assert len(stale) <= 1, stale  # (before its first frames)


def test_the_run_kept_in_memory_reads_as_its_file_and_gives_the_same_summary(tmp_path):
    # The kept recording holds each message decoded as the recorder decoded it (the summary then
    # decodes nothing): every topic must read as the file does, a broken camera's NaNs and all.
    from platoon.analysis.metrics import summary

    over = ["platoon.followers=3", "sim.duration=4", "camera.bad=0.2"]
    res = LocalEngine(load_config("paper", over), record=tmp_path / "kept.mcap").run()
    assert res.ok and res.kept is not None, res
    back = read_recording(tmp_path / "kept.mcap")
    ours = [t for t in back.messages if not t.startswith("foxglove/")]  # (the viewer's, not kept)
    assert list(res.kept.messages) == ours
    given = res.kept.messages._given
    assert any(t.endswith("world/f1/pose") for t in given) and any("diagnostics" in t for t in given)
    for topic in ours:
        mine, theirs = res.kept.messages[topic], back.messages[topic]
        assert [(lt, data) for lt, _, data in mine] == [(lt, data) for lt, _, data in theirs], topic
        assert repr([m for _, m, _ in mine]) == repr([m for _, m, _ in theirs]), topic
    assert repr(summary(res.kept)) == repr(summary(back))


def test_a_topic_with_one_message_not_given_decoded_is_decoded_whole():
    from platoon.io.recording import Recording

    rec = Recording(Path("x.mcap"))
    rec.messages.add("a", 1, b'{"t":1}', {"t": 1})
    rec.messages.add("a", 2, b'{"t":2}')  # not given: the list is decoded from the bytes
    rec.messages.add("b", 1, b'{"t":1}', {"t": 1, "given": True})
    rec.messages.add("c", 1, b"[1]")  # JSON, not an object: never given decoded
    rec.messages.add("c", 2, b'{"t":2}', {"t": 2})
    assert rec.messages["a"] == [(1, {"t": 1}, b'{"t":1}'), (2, {"t": 2}, b'{"t":2}')]
    assert rec.messages["b"] == [(1, {"t": 1, "given": True}, b'{"t":1}')]
    assert rec.messages["c"] == [(1, [1], b"[1]"), (2, {"t": 2}, b'{"t":2}')]


def test_a_recording_held_as_bytes_keeps_no_decoded_form():
    from platoon.io.recording import Recorder, Recording

    held = Recording(Path("x.mcap"), as_decoded=False)
    rec = Recorder(None, keep=held)
    rec.write("platoon/r/cmd/f1", b'{"t":0.11,"omega_l":1.0}', {"t": 0.11, "omega_l": 1.0, "mine": True})
    assert held.messages.raw("platoon/r/cmd/f1") == [(110_000_000, b'{"t":0.11,"omega_l":1.0}')]
    assert not held.messages.decoded("platoon/r/cmd/f1")
    assert held.topic("cmd/f1") == [{"t": 0.11, "omega_l": 1.0}]  # decoded from its bytes
