"""The real platoon: a Zenoh router on loopback, one OS process per node, a real MCAP file.

What a run does (safety in ground truth, the chain settling, the camera's faults survived) is
the same on both engines (tests/runtime/test_engines.py): those tests run on the one-process
engine (``engine="local"``); what only processes do (grouping, the realtime clock, nodes by
hand, garbage on the bus, kills, signals) runs them.
"""

import json
import math
import subprocess
import sys
import time

import numpy as np
import pytest

from agents.local import LocalEngine
from platoon.analysis.metrics import summary
from platoon.config import load_config
from platoon.io.recording import read_recording
from platoon.problem.leader import profile
from platoon.runtime.launcher import launch

#: Every test here starts real processes.
pytestmark = pytest.mark.slow


def ticks_of(cfg) -> int:
    """Control ticks of a run of ``cfg``: what every robot commands once."""
    return round(cfg.sim.duration / cfg.mpc.Ts)


def run_platoon(tmp_path, overrides, name="run", engine="processes", record=True):
    """A run of ``overrides`` on ``engine``; (config, result, recording: the file's, or what it held)."""
    cfg = load_config(None, overrides)
    if engine == "local":
        res = LocalEngine(cfg, record=tmp_path / f"{name}.mcap" if record else False).run()
    else:
        res = launch(cfg, None, overrides, record=tmp_path / f"{name}.mcap")
    assert res.ok, f"run failed: {res.returncodes}, logs in {tmp_path}"
    return cfg, res, read_recording(res.recording) if record else res.kept


def check_platoon(cfg, rec):
    p = cfg.mpc_params()
    prof = profile(cfg.leader.profile)
    m = summary(rec)["followers"]
    assert sorted(m, key=lambda n: int(n[1:])) == [f"f{k}" for k in range(1, cfg.platoon.followers + 1)]
    for name, fm in m.items():
        # Ground truth, with the measurement margin on Eq. 13 (paper.toml: "auto").
        assert fm["min_gap_m"] >= p.d_safe, (name, fm["min_gap_m"])
        assert fm["max_abs_omega"] <= 2 * math.pi + 1e-9, name
        assert fm["collisions"] == 0
    # After the leader stops, every follower settles at d_safe + margin + eps +- 2 cm (truth).
    names = ["leader"] + list(m)
    last = {n: rec.topic(f"world/{n}/pose")[-1] for n in names}
    assert last["leader"]["t"] > prof.duration + 2.0
    for a, b in zip(names, names[1:]):
        gap = math.hypot(last[b]["x"] - last[a]["x"], last[b]["y"] - last[a]["y"])
        assert abs(gap - p.desired_distance((0.0, 0.0))) <= 0.02, (b, gap)
    # Every follower is behind its predecessor: it looks at it, not away.
    for a, b in zip(names, names[1:]):
        d = (last[a]["x"] - last[b]["x"], last[a]["y"] - last[b]["y"])
        assert d[0] * math.cos(last[b]["theta"]) + d[1] * math.sin(last[b]["theta"]) > 0


def test_one_follower_paper_scenario(tmp_path):
    cfg, res, rec = run_platoon(tmp_path, [], engine="local")
    check_platoon(cfg, rec)
    # Channels of the contract, with the contract's fields.
    run = res.run
    topics = set(rec.messages)
    for key in (
        f"platoon/{run}/world/leader/pose",
        f"platoon/{run}/camera/f1/pose",
        f"platoon/{run}/cmd/f1",
        f"platoon/{run}/cmd/leader",
        f"platoon/{run}/mpc/f1/diagnostics",
        "foxglove/tf",
        "foxglove/scene",
        "foxglove/f1/gap",
        "foxglove/f1/wheels",
        "foxglove/f1/status",
        "foxglove/leader/wheels",
    ):
        assert key in topics, key
    cmd = rec.topic("cmd/f1")[10]
    assert {"t", "tick", "omega_l", "omega_r"} <= set(cmd)
    diag = rec.topic("mpc/f1/diagnostics")[10]
    assert {"t", "tick", "feasible", "cost", "modes", "solve_ms", "margin", "d_des"} <= set(diag)
    # Issue 14: the margin in use, and the desired distance of the step (constant spacing).
    p = cfg.mpc_params()
    assert diag["margin"] == pytest.approx(cfg.margin()) and cfg.margin() > 0.01
    assert diag["d_des"] == pytest.approx(p.d_safe + p.margin + p.eps)
    fm = summary(rec)["followers"]["f1"]
    assert fm["margin_m"] == pytest.approx(cfg.margin())
    assert 0 < fm["spacing_error_rms_m"] <= fm["spacing_error_peak_m"]
    cam = rec.topic("camera/f1/pose")[5]
    assert {"t", "x", "y", "theta"} <= set(cam)
    # Camera frames are 30 fps captures, quantised and noisy around the truth.
    ts = [m["t"] for m in rec.topic("camera/f1/pose")]
    assert np.allclose(np.diff(ts), 1 / 30, atol=1e-6)
    assert rec.metadata["versions"]["python"] and rec.config["mpc"]["horizon"] == 2
    # log_time is sim time.
    log_times = [lt for lt, _, _ in rec.messages[f"platoon/{run}/cmd/f1"]]
    assert log_times[1] == pytest.approx(0.11e9, abs=1)


def test_three_followers_chain(tmp_path):
    cfg, res, rec = run_platoon(tmp_path, ["platoon.followers=3"], engine="local", record=False)
    check_platoon(cfg, rec)
    # The controllers used delayed frames: own frames at least one latency old.
    d = rec.topic("mpc/f3/diagnostics")[50]
    assert d["t"] - d["own_t"] >= cfg.camera.latency - 1e-9


def test_leader_emergency_stop_keeps_a_chain_of_five_apart(tmp_path):
    """Issue 5, part 6: the leader stops dead from full speed; default camera and controller."""
    over = ["platoon.followers=5", 'leader.profile="emergency_stop"', "sim.duration=9.0"]
    cfg, _, rec = run_platoon(tmp_path, over, engine="local", record=False)
    m = summary(rec)["followers"]
    gaps = {n: fm["min_gap_m"] for n, fm in m.items()}
    print("FIGURE emergency stop min gaps:", {n: round(g, 4) for n, g in gaps.items()})
    assert min(gaps.values()) >= cfg.mpc.d_safe, gaps  # ground truth, with the margin
    assert all(fm["collisions"] == 0 for fm in m.values())
    # Followers stood rather than back towards the robot behind them.
    assert sum(fm["held_back_steps"] for fm in m.values()) > 0
    # An infeasible step sends the safe fallback: straight wheel speeds (docs/design.md).
    for n in m:
        cmds = {c["tick"]: c for c in rec.topic(f"cmd/{n}")}
        for d in rec.topic(f"mpc/{n}/diagnostics"):
            if not d["feasible"] and "status" not in d:
                assert cmds[d["tick"]]["omega_l"] == cmds[d["tick"]]["omega_r"], (n, d["tick"])
    # The paper's loop (frames as they are, backing up to win eps back, no margin) closes in further.
    paper = ["mpc.own_filter=1.0", "mpc.lead_window=0.0", 'mpc.back_off="always"', "mpc.margin=0"]
    _, _, rec_paper = run_platoon(tmp_path, over + paper, name="paper_loop", engine="local", record=False)
    worst_paper = min(fm["min_gap_m"] for fm in summary(rec_paper)["followers"].values())
    assert worst_paper < min(gaps.values())


def test_a_chain_of_ten_stays_out_of_d_safe_in_ground_truth(tmp_path):
    """Issue 14: K = 10, paper scenario, seed 0, default camera.  With the measurement margin on
    Eq. 13 ("auto") no true gap goes inside d_safe; without it (the estimate alone) one does."""
    over = ["platoon.followers=10", "sim.duration=60.0", "sim.seed=0"]
    cfg, _, rec = run_platoon(tmp_path, over, engine="local", record=False)
    check_platoon(cfg, rec)  # every true gap >= d_safe, no collision, settled at d_des
    worst = min(fm["min_gap_m"] for fm in summary(rec)["followers"].values())
    # Without the margin the first true gap inside d_safe comes at about 15 s (f7), when the
    # leader's stop reaches the middle of the chain: 20 s of it show that.
    bare = over + ["mpc.margin=0", "sim.duration=20.0"]
    _, _, rec_bare = run_platoon(tmp_path, bare, name="no_margin", engine="local", record=False)
    worst_bare = min(fm["min_gap_m"] for fm in summary(rec_bare)["followers"].values())
    print(f"FIGURE K=10 worst true gap: margin auto {worst:.4f} m, margin 0 {worst_bare:.4f} m")
    assert worst_bare < cfg.mpc.d_safe <= worst


def test_controllers_share_processes_and_decide_the_same(tmp_path):
    """run.controllers_per_process: fewer processes, the same commands byte for byte."""
    over = ["platoon.followers=4", "sim.duration=3.0", "sim.seed=2"]
    spawned = {}
    cfg = load_config(None, over + ["run.controllers_per_process=3"])
    res = launch(
        cfg,
        None,
        over + ["run.controllers_per_process=3"],
        record=tmp_path / "grouped.mcap",
        on_spawn=spawned.update,
    )
    assert res.ok, res.returncodes
    groups = {p.pid: p for n, p in spawned.items() if n.startswith("controller-")}
    assert len(groups) == 2  # f1-f3 in one process, f4 alone
    assert spawned["controller-f1"] is spawned["controller-f3"] is not spawned["controller-f4"]
    rec = read_recording(res.recording)
    _, solo, rec_solo = run_platoon(tmp_path, over, "solo")
    for robot in ("f1", "f2", "f3", "f4"):
        a = [d for _, _, d in rec.messages[f"platoon/{res.run}/cmd/{robot}"]]
        b = [d for _, _, d in rec_solo.messages[f"platoon/{solo.run}/cmd/{robot}"]]
        assert len(a) == ticks_of(cfg) and a == b, robot
    # Per-controller control latency is measured in both (timing/world + step_start).
    from platoon.studies.bench_platoon import latency_figures

    lat, trips = latency_figures(rec)
    n = ticks_of(cfg)
    assert len(lat) == cfg.platoon.followers * n and (lat > 0).all() and len(trips) == n


def test_lockstep_runs_are_reproducible(tmp_path):
    over = ["platoon.followers=2", "sim.duration=6.0", "sim.seed=7"]
    _, a, ra = run_platoon(tmp_path, over, "a")
    _, b, rb = run_platoon(tmp_path, over, "b")
    assert a.run != b.run
    for robot in ("leader", "f1", "f2"):
        pa = [data for _, _, data in ra.messages[f"platoon/{a.run}/cmd/{robot}"]]
        pb = [data for _, _, data in rb.messages[f"platoon/{b.run}/cmd/{robot}"]]
        assert len(pa) == len(pb) == ticks_of(load_config(None, over)) and pa == pb, robot
    # A different seed changes the camera noise, and so the commands.
    _, c, rc = run_platoon(tmp_path, ["platoon.followers=2", "sim.duration=6.0", "sim.seed=8"], "c", "local")
    pc = [data for _, _, data in rc.messages[f"platoon/{c.run}/cmd/f1"]]
    assert pc != [data for _, _, data in ra.messages[f"platoon/{a.run}/cmd/f1"]]


def test_mcap_library_reads_recording_summary(tmp_path):
    from mcap.reader import make_reader

    _, res, _ = run_platoon(tmp_path, ["sim.duration=2.0"], engine="local")
    with open(res.recording, "rb") as f:
        reader = make_reader(f)
        summ = reader.get_summary()
        assert summ is not None and summ.statistics.message_count > 100
        schemas = {s.name for s in summ.schemas.values()}
        channels = {c.topic: c.message_encoding for c in summ.channels.values()}
    assert {"platoon.Pose", "platoon.Command", "foxglove.FrameTransforms", "foxglove.SceneUpdate"} <= schemas
    assert channels["foxglove/scene"] == "protobuf" and channels[f"platoon/{res.run}/cmd/f1"] == "json"


def test_realtime_clock_paces_and_counts_deadline_misses(tmp_path):
    cfg, res, rec = run_platoon(tmp_path, ['run.clock="realtime"', "sim.duration=2.0"])
    # Paced by the wall clock; a command takes well under Ts / 2, so misses are at most the
    # scheduling hiccups of this shared 2-core machine (under 10% of robot-ticks), each named.
    assert res.wall_time >= 2.0
    assert res.done["deadline_misses"] <= 0.1 * 18 * 2
    assert len(res.done["missed"]) <= res.done["deadline_misses"]
    # A deadline no command can meet: every tick is a miss for every robot, and it is counted.
    _, res2, _ = run_platoon(
        tmp_path, ['run.clock="realtime"', "sim.duration=1.0", "run.deadline=1e-6"], "late"
    )
    assert res2.done["deadline_misses"] >= 2 * 9 - 2


def test_run_cli_bad_config_exits_2():
    out = subprocess.run(
        [sys.executable, "-m", "platoon.commands.cli", "run", "--set", "camera.fps=-1"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2 and "camera.fps" in out.stderr and "Traceback" not in out.stderr


def test_node_started_by_hand_joins_a_run(tmp_path, background_run):
    """`platoon run --listen --external` waits for a `platoon node` started separately."""
    run = background_run(["sim.duration=2.0"], "handmade", external=("controller-f1",))
    endpoint = run.endpoint
    cred = run.credential("controller-f1")  # the run's credential for the node
    cmd = [sys.executable, "-m", "platoon.commands.cli", "node", "controller", "--run", "handmade",
           "--robot", "f1", "--connect", endpoint, "--set", "sim.duration=2.0"]  # fmt: skip
    # Without the credential the router refuses it (exit 2, one line).
    bare = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert bare.returncode == 2 and "cannot connect" in bare.stderr, bare.stderr
    node = subprocess.Popen([*cmd, "--auth", str(cred)])
    try:
        res = run.result(timeout=60)
        assert node.wait(timeout=30) == 0
    finally:
        if node.poll() is None:
            node.kill()
            node.wait()
    assert res.ok and res.run == "handmade"
    rec = read_recording(res.recording)
    assert len(rec.topic("cmd/f1")) == ticks_of(load_config(None, ["sim.duration=2.0"]))


def test_garbage_on_the_bus_is_dropped_and_counted(tmp_path, connect_when_up, background_run):
    """Malformed, oversized and wrong-schema payloads on the run's keys: every node keeps going."""

    # Without access control (run.secure off) a stranger reaches every key: the nodes' own
    # checks are the line tested here (with it on, the router drops such puts first).
    run = background_run(["sim.duration=3.0", "run.secure=false"], "junk")
    endpoint, t, out = run.endpoint, run.thread, run.out
    stranger = None
    try:
        stranger = connect_when_up(endpoint)
        junk = [
            b"not json",
            b"[1, 2]",
            b'{"t": "soon"}',
            b'{"t": 1, "tick": 1, "omega_l": NaN, "omega_r": 0}',
            b"x" * 70_000,
            b'{"t": 0.5, "tick": 3, "frames": {"f1": "?"}}',
        ]
        keys = [
            "world/f1/pose",
            "world/leader/pose",
            "camera/f1/pose",
            "camera/leader/pose",
            "camera/ready",
            "cmd/f1",
            "cmd/leader",
            "clock",
            "world/done",
        ]
        # From the run's first tick on (a loaded machine's start-up alone can take seconds), for
        # 1.5 s: every node is up and running then, and the run has time to end cleanly after.
        import threading

        ticking = threading.Event()
        sub = stranger.declare_subscriber("platoon/junk/clock", lambda sample: ticking.set())
        ticking.wait(timeout=60)
        deadline = time.monotonic() + 1.5
        while time.monotonic() < deadline and t.is_alive():
            for k in keys:
                for j in junk:
                    stranger.put(f"platoon/junk/{k}", j)
            time.sleep(0.05)
        sub.undeclare()
    finally:
        if stranger is not None:
            stranger.close()
        t.join(timeout=60)
    res = out["res"]
    assert res.ok, res.returncodes
    assert res.done["reason"] == "duration" and res.done["dropped"] > 0
    rec = read_recording(res.recording)
    diags = [d for d in rec.topic("mpc/f1/diagnostics") if "dropped" in d]
    assert diags[-1]["dropped"] > 0
    ready = [m for m in rec.topic("camera/ready") if "dropped" in m]
    assert ready[-1]["dropped"] > 0
    assert len(rec.topic("cmd/f1")) >= 27


def test_two_runs_at_once_stay_apart(tmp_path):
    """Each run has its own router on its own loopback port and its own key space."""
    import threading

    over = ["sim.duration=3.0", "platoon.followers=1"]
    cfg = load_config(None, over)
    results = {}

    def go(name):
        results[name] = launch(cfg, None, over, record=tmp_path / f"{name}.mcap")

    threads = [threading.Thread(target=go, args=(n,)) for n in ("a", "b")]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    a, b = results["a"], results["b"]
    assert a.ok and b.ok and a.run != b.run
    for res in (a, b):
        rec = read_recording(res.recording)
        assert {t.split("/")[1] for t in rec.messages if not t.startswith("foxglove/")} == {res.run}
        assert len(rec.topic("cmd/f1")) == ticks_of(cfg)
    # Both lockstep runs, one seed: the same commands, each in its own recording.
    ca = [d for _, _, d in read_recording(a.recording).messages[f"platoon/{a.run}/cmd/f1"]]
    cb = [d for _, _, d in read_recording(b.recording).messages[f"platoon/{b.run}/cmd/f1"]]
    assert ca == cb


class _KillAt:
    """SIGKILL node ``name`` once the run's clock reaches sim time ``t`` [s]: on an event of the
    run (its tick), not a fixed time after the processes were spawned (a slow start would let
    that land before tick 0)."""

    def __init__(self, name: str, t: float) -> None:
        self.name, self.t = name, t
        self.procs: dict = {}
        self.killed: float | None = None

    def spawned(self, procs) -> None:
        self.procs = procs

    def tick(self, t: float) -> None:
        import os
        import signal

        if self.killed is None and t >= self.t:
            os.kill(self.procs[self.name].pid, signal.SIGKILL)
            self.killed = time.monotonic()

    def launch(self, cfg, over, record, **kwargs):
        res = launch(cfg, None, over, record=record, on_spawn=self.spawned, on_tick=self.tick, **kwargs)
        assert self.killed is not None, f"the run never reached t = {self.t} s"
        return res


def test_watchdog_brakes_a_robot_whose_controller_was_killed(tmp_path):
    over = ['run.clock="realtime"', 'run.on_failure="brake"', "platoon.followers=2", "sim.duration=5.0"]
    cfg = load_config(None, over)
    res = _KillAt("controller-f1", 1.5).launch(cfg, over, tmp_path / "wd.mcap")
    assert res.failed == ["controller-f1"] and res.done["reason"] == "duration"
    rec = read_recording(res.recording)
    brakes = [e for e in rec.topic("world/events") if e["kind"] == "watchdog_brake"]
    assert [e["robots"] for e in brakes] == [["f1"]]
    last_cmd = rec.topic("cmd/f1")[-1]["t"]
    # Braked within the watchdog timeout of its last command, and still ever after.
    assert brakes[0]["t"] - last_cmd <= cfg.run.watchdog_periods * cfg.mpc.Ts + 1e-9
    print(f"FIGURE watchdog: braked {brakes[0]['t'] - last_cmd:.3f} s after the last command")
    f1 = [p for p in rec.topic("world/f1/pose") if p["t"] >= brakes[0]["t"] + cfg.mpc.Ts]
    assert max(math.dist((a["x"], a["y"]), (f1[-1]["x"], f1[-1]["y"])) for a in f1) < 1e-9
    # The robot behind keeps its gap; nobody collides.
    m = summary(rec)["followers"]
    assert m["f2"]["min_gap_m"] >= cfg.mpc.d_safe - 0.005 and m["f2"]["collisions"] == 0
    print(f"FIGURE watchdog: f2 min gap {m['f2']['min_gap_m']:.4f} m")


def test_a_dead_node_stops_the_run_by_default(tmp_path):
    import os

    over = ["platoon.followers=2", "sim.duration=60.0", "run.cmd_timeout=30.0"]
    cfg = load_config(None, over)
    killer = _KillAt("controller-f2", 2.0)
    res = killer.launch(cfg, over, tmp_path / "stop.mcap")
    seen = killer.procs
    assert not res.ok and res.failed == ["controller-f2"]
    detect = res.seen_failing["controller-f2"] - killer.killed
    print(f"FIGURE dead node: seen {detect * 1e3:.0f} ms after SIGKILL, run over in {res.wall_time:.1f} s")
    assert detect < 1.0
    assert res.done["reason"].startswith("stopped: node controller-f2 died")
    assert res.wall_time < 15
    rec = read_recording(res.recording)
    assert not rec.truncated
    assert any(e["kind"] == "stop" for e in rec.topic("world/events"))
    for p in seen.values():  # every process of the run is gone
        assert p.poll() is not None
        try:
            os.kill(p.pid, 0)
            alive = True
        except ProcessLookupError:
            alive = False
        assert not alive


def _run_processes(run: str) -> list[int]:
    """PIDs of processes one of whose command-line arguments is ``run`` (the run's id).

    The whole argument, not a part of one: run ``sigSIGTERM``'s test, beside run
    ``sigSIGTERM-all``'s on the other worker, counted and killed that run's nodes as its own
    (both tests failed, in 3 of about 10 whole runs).
    """
    import os

    pids = []
    want = run.encode()
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/cmdline", "rb") as f:
                    # (a node the fork server made has its command line as one string)
                    args = f.read().replace(b"\0", b" ").split()
            except OSError:
                continue
            if want in args:
                pids.append(int(d))
    return pids


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM", "SIGTERM-all"])
def test_signal_shuts_the_run_down_cleanly(tmp_path, sig, connect_when_up):
    """Ctrl-C or SIGTERM to ``platoon run``; or SIGTERM to every process of the run at once
    (systemd's KillMode=control-group, a container's stop; issue 35, item 5: the recorder died
    with its file unfinished)."""
    import os
    import signal

    import zenoh

    from platoon.io.bus import free_port
    from platoon.io.messages import Keys

    rec_path = tmp_path / "sig.mcap"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    p = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "platoon.commands.cli",
            "run",
            "--listen",
            endpoint,
            "--set",
            "run.secure=false",  # so that this test may listen to the clock
            "--clock",
            "realtime",
            "--duration",
            "60",
            "--run-id",
            f"sig{sig}",
            "--followers",
            "5" if sig == "SIGTERM-all" else "1",
            "--record",
            str(rec_path),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        # The signal comes while the run runs: once its clock is past 1 s of sim time.
        clock = connect_when_up(endpoint, tries=600).declare_subscriber(
            Keys(f"sig{sig}").clock, zenoh.handlers.FifoChannel(1 << 12)
        )
        deadline, t = time.monotonic() + 60, 0.0
        while t < 1.0 and time.monotonic() < deadline:
            s = clock.try_recv()
            if s is None:
                time.sleep(0.01)
            else:
                t = json.loads(s.payload.to_bytes()).get("t", 0.0)
        assert t >= 1.0, "the run never ticked"
        t0 = time.monotonic()
        if sig == "SIGTERM-all":
            every = [p.pid, *_run_processes(f"sig{sig}")]
            assert len(every) >= 8, every  # the launcher, world, camera, leader, recorder, controllers
            for pid in every:
                os.kill(pid, signal.SIGTERM)
        else:
            p.send_signal(getattr(signal, sig))
        out, errs = p.communicate(timeout=10)
        took = time.monotonic() - t0
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        left = _run_processes(f"sig{sig}")
        for pid in left:  # never leave a run's nodes behind, even when this test fails
            os.kill(pid, signal.SIGKILL)
    assert left == [], "nodes outlived the launcher"
    assert p.returncode == 130, errs
    print(f"FIGURE {sig}: exit 130 after {took:.2f} s")
    assert took < 5.0
    assert "interrupted" in errs and "Traceback" not in errs, (out, errs)
    assert _run_processes(f"sig{sig}") == []  # the launcher reaped every node before it exited
    rec = read_recording(rec_path)
    assert not rec.truncated  # summary and footer written
    if sig != "SIGTERM-all":  # (there the world ends with the rest, before any stop)
        assert any(e["kind"] == "stop" for e in rec.topic("world/events"))
    assert rec.topic("cmd/f1") and "nodes" in rec.metadata


def test_recording_survives_a_hard_kill(tmp_path):
    import os
    import signal

    over = ['run.clock="realtime"', "sim.duration=60.0"]
    cfg = load_config(None, over)
    ticks: list[float] = []

    procs: dict = {}

    def tick(t: float) -> None:
        ticks.append(t)
        if t >= 2.5 and procs:  # the run's third second: every node has written for a while
            for p in procs.values():
                os.kill(p.pid, signal.SIGKILL)
            procs.clear()

    res = launch(cfg, None, over, record=tmp_path / "killed.mcap", on_spawn=procs.update, on_tick=tick)
    assert not res.ok
    rec = read_recording(res.recording)
    assert rec.truncated
    last = max(lt for msgs in rec.messages.values() for lt, _, _ in msgs) / 1e9
    assert ticks[-1] > 1.5 and last >= ticks[-1] - 1.0, (last, ticks[-1])
    print(
        f"FIGURE SIGKILL: {res.recording.stat().st_size} bytes kept, last message at {last:.2f} s sim, "
        f"last tick seen {ticks[-1]:.2f} s"
    )
    out = subprocess.run(
        [sys.executable, "-m", "platoon.commands.cli", "info", str(res.recording)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0 and "truncated" in out.stderr
    out = subprocess.run(
        [sys.executable, "-m", "platoon.commands.cli", "replay", str(res.recording)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0 and "truncated" in out.stderr, out.stdout


def test_camera_faults_are_survived_and_counted(tmp_path):
    """Drops, bursts, latency spikes, NaN and out-of-field poses: last good estimates are used,
    a view older than mpc.max_age brakes, and the diagnostics count it all."""
    over = [
        "platoon.followers=2",
        "sim.duration=10.0",
        "camera.drop=0.2",
        "camera.burst=0.02",
        "camera.burst_len=20",
        "camera.spike=0.05",
        "camera.bad=0.05",
    ]
    cfg, res, rec = run_platoon(tmp_path, over, "faults", engine="local", record=False)
    m = summary(rec)["followers"]
    for name in ("f1", "f2"):
        d = rec.topic(f"mpc/{name}/diagnostics")[-1]
        assert d["dropped"] > 0 and d["rejected"] > 0 and d["stale_steps"] > 0
        assert m[name]["min_gap_m"] >= cfg.mpc.d_safe - 0.005 and m[name]["collisions"] == 0
    # Stale steps command a standstill.
    stale_ticks = {d["tick"] for d in rec.topic("mpc/f1/diagnostics") if d.get("status") == "stale"}
    assert all(c["omega_l"] == c["omega_r"] == 0.0 for c in rec.topic("cmd/f1") if c["tick"] in stale_ticks)
    # Spiked frames arrive late: some commands used an own frame older than the base latency.
    ages = [
        d["t"] - d["own_t"] for d in rec.topic("mpc/f1/diagnostics") if "own_t" in d and "status" not in d
    ]
    assert max(ages) > cfg.camera.latency + 0.1


def test_a_restarted_controller_rejoins_and_the_run_completes(tmp_path):
    over = ['run.on_failure="restart"', "platoon.followers=2", "sim.duration=40.0"]
    cfg = load_config(None, over)
    res = _KillAt("controller-f2", 1.5).launch(cfg, over, tmp_path / "restart.mcap")
    assert res.restarted == ["controller-f2"], res.returncodes
    assert res.ok and res.done["reason"] == "duration"
    rec = read_recording(res.recording)
    ticks = [c["tick"] for c in rec.topic("cmd/f2")]
    assert ticks == list(range(len(ticks))) and len(ticks) == round(40.0 / cfg.mpc.Ts)  # no tick lost
    m = summary(rec)["followers"]
    assert m["f2"]["min_gap_m"] >= cfg.mpc.d_safe - 0.005 and m["f2"]["collisions"] == 0


def test_losing_a_hand_started_node_is_seen_by_its_liveliness(tmp_path, background_run):
    """An external node has no process here: its liveliness token going away is the failure."""

    import threading

    over = ['run.clock="realtime"', "sim.duration=60.0"]
    ticking = threading.Event()  # the run's second second: the node has joined and commands
    run = background_run(
        over, "lively", external=("controller-f1",), on_tick=lambda t: t >= 1.0 and ticking.set()
    )
    endpoint, t, out = run.endpoint, run.thread, run.out
    cred = run.credential("controller-f1")
    node = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "platoon.commands.cli",
            "node",
            "controller",
            "--run",
            "lively",
            "--robot",
            "f1",
            "--connect",
            endpoint,
            "--auth",
            str(cred),
            *sum((["--set", o] for o in over), []),
        ]
    )
    try:
        assert ticking.wait(timeout=60), "the run never reached 1 s"
        node.kill()
        killed = time.monotonic()
        t.join(timeout=30)
        seen_after = time.monotonic() - killed
    finally:
        if node.poll() is None:
            node.kill()
        node.wait()
    res = out["res"]
    assert res.failed == ["controller-f1"] and "controller-f1" in res.done["reason"], (
        res.done,
        res.returncodes,
    )
    assert res.seen_failing["controller-f1"] - killed < 1.0  # seen within 1 s
    print(
        f"FIGURE liveliness: seen {(res.seen_failing['controller-f1'] - killed) * 1e3:.0f} ms after the kill"
    )
    assert seen_after < 5.0


def _kind_of(pid: int) -> str:
    """The node kind a process's command line names (``python -m agents KIND ...``)."""
    with open(f"/proc/{pid}/cmdline", "rb") as f:
        words = f.read().replace(b"\0", b" ").decode().split()
    if "agents.zygote" in words:
        return "zygote"
    return words[words.index("agents") + 1] if "agents" in words else ""


def test_nodes_end_when_their_launcher_is_killed_hard(tmp_path):
    """SIGKILL takes the launcher and its router: every node must go too, none left waiting."""
    import os
    import signal
    import subprocess
    import sys

    run_id = f"orphans-{os.getpid()}"
    cli = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "platoon.commands.cli",
            "run",
            "--run-id",
            run_id,
            "--clock",
            "realtime",
            "--duration",
            "60",
            "--record",
            str(tmp_path / "killed.mcap"),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    try:
        # Running: the clock has ticked (the world logs nothing per tick; the recording grows).
        recording = tmp_path / "killed.mcap"
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and (not recording.exists() or recording.stat().st_size < 20_000):
            time.sleep(0.2)
        nodes = [p for p in _run_processes(run_id) if p != cli.pid]
        kinds = sorted(_kind_of(p) for p in nodes)
        # The five nodes (forked, each named as if spawned) and the fork server.
        assert kinds == ["camera", "controller", "leader", "recorder", "world", "zygote"], kinds
        cli.kill()
        cli.wait()
        deadline = time.monotonic() + 5
        while _run_processes(run_id) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert _run_processes(run_id) == []
    finally:
        for pid in _run_processes(run_id):
            os.kill(pid, signal.SIGKILL)
        if cli.poll() is None:
            cli.kill()
            cli.wait()
