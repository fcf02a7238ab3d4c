"""Contract tests of every node kind, driven message by message on an in-memory bus.

No Zenoh, no process: the node's ``run`` gets a :class:`MemoryBus`, and the test plays the other
end from the router's idle hook (what the node waits for, it gets when it waits).  Each test
checks what comes out for what goes in, that bad payloads are dropped and counted, and that two
runs give the same bytes.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest

from agents import camera, controller, leader, recorder, world
from platoon.config import load_config
from platoon.control.controller import from_config
from platoon.control.observation import smooth_frames
from platoon.io.graph import run_graph
from platoon.io.messages import Keys, decode, encode, parse, per_robot, poses_payload
from platoon.io.recording import read_recording
from platoon.io.transport import Drained, MemoryRouter, key_matches
from platoon.problem.chain import robot_names
from platoon.problem.leader import profile

KEYS = Keys("contract")


def feeder(script: Iterator[list[tuple[str, bytes]]]) -> Callable[[MemoryRouter], bool]:
    """An idle hook that puts the next batch of ``script`` each time a node waits."""

    def idle(router: MemoryRouter) -> bool:
        batch = next(script, None)
        if batch is None:
            return False
        for key, payload in batch:
            router.put(key, payload)
        return True

    return idle


def clock(tick: int, Ts: float, **extra) -> bytes:
    return encode({"t": round(tick * Ts, 9), "tick": tick, **extra})


def decoded(router: MemoryRouter, expr: str) -> list[dict]:
    """Messages on keys matching ``expr``; a robot's pose key finds its poses in the batches."""
    out = []
    for key, payload in router.log:
        for k, _, p in per_robot(key, payload) or [(key, 0.0, payload)]:
            if key_matches(expr, k):
                out.append(json.loads(p))
    return out


def test_key_expressions_match_as_zenoh_does():
    assert key_matches("platoon/r/cmd/*", "platoon/r/cmd/f1")
    assert not key_matches("platoon/r/cmd/*", "platoon/r/cmd/f1/x")
    assert key_matches("platoon/r/**", "platoon/r/world/f1/pose")
    assert key_matches("platoon/r/world/*/pose", "platoon/r/world/leader/pose")
    assert not key_matches("platoon/r/world/*/pose", "platoon/r/camera/leader/pose")
    assert key_matches("a/**/c", "a/c") and key_matches("a/**/c", "a/b/b/c")


# ---------------------------------------------------------------- leader
def run_leader(cfg, script):
    router = MemoryRouter(on_idle=feeder(iter(script)))
    code = leader.run(cfg, router.bus("leader"), KEYS)
    return code, router


def test_a_final_tick_ahead_ends_a_node_and_one_behind_does_not():
    from platoon.io.wire import in_sequence

    Ts = 0.11
    final = {"t": round(22 * Ts, 9), "tick": 22, "final": True}
    assert in_sequence(final, 21, Ts)  # the run ended while this node waited for tick 21
    assert not in_sequence({"t": round(22 * Ts, 9), "tick": 22}, 21, Ts)  # a tick ahead: no
    assert not in_sequence({**final, "tick": 20, "t": round(20 * Ts, 9)}, 21, Ts)  # stale: no
    assert not in_sequence({**final, "t": 1.0}, 21, Ts)  # its time and tick disagree: no


def test_leader_answers_each_tick_in_sequence_and_drops_the_rest():
    cfg = load_config()
    Ts = cfg.mpc.Ts
    script = [
        [(KEYS.clock, clock(0, Ts))],
        [(KEYS.clock, b"not json")],
        [(KEYS.clock, clock(5, Ts))],  # out of sequence: dropped
        [(KEYS.clock, encode({"t": 0.5, "tick": 1}))],  # wrong time for tick 1: dropped
        [(KEYS.clock, clock(1, Ts))],
        [(KEYS.clock, clock(2, Ts))],
        [(KEYS.clock, clock(3, Ts, final=True))],
    ]
    code, router = run_leader(cfg, script)
    assert code == 0
    cmds = decoded(router, KEYS.cmd("leader"))
    assert [c["tick"] for c in cmds] == [0, 1, 2]
    prof = profile(cfg.leader.profile)
    for c in cmds:
        assert (c["omega_l"], c["omega_r"]) == prof.wheels(c["t"], cfg.robot.r, cfg.robot.l)
    assert "leader" in router.alive
    # Deterministic: the same inputs give the same bytes.
    assert run_leader(cfg, script)[1].log == router.log


def test_leader_stops_on_done_and_waits_for_ticks():
    cfg = load_config()
    done = encode({"t": 0.11, "tick": 1, "reason": "duration"})
    code, router = run_leader(
        cfg, [[(KEYS.clock, clock(0, cfg.mpc.Ts))], [(KEYS.done, done), (KEYS.clock, clock(1, cfg.mpc.Ts))]]
    )
    assert code == 0 and len(router.published(KEYS.cmd("leader"))) == 1
    with pytest.raises(Drained):  # nothing comes: a leader waits for the clock, it never invents one
        run_leader(cfg, [])


# ---------------------------------------------------------------- world
class Commander:
    """Plays every controller and the leader: answers each clock tick with fixed wheel speeds."""

    def __init__(
        self, cfg, wheels: dict[str, tuple[float, float]], junk: int = 0, camera: bool = True
    ) -> None:
        self.cfg, self.wheels, self.junk, self.camera = cfg, wheels, junk, camera
        self.answered = -1

    def __call__(self, router: MemoryRouter) -> bool:
        ticks = [m for m in decoded(router, KEYS.clock) if not m.get("final")]
        if not ticks or ticks[-1]["tick"] == self.answered:
            return False
        tick = ticks[-1]
        self.answered = tick["tick"]
        if self.camera:  # plays the camera too: its frames of the tick are out
            router.put(KEYS.camera_ready, encode({"t": tick["t"], "tick": tick["tick"], "frames": {}}))
        if self.junk:
            self.junk -= 1
            router.put(KEYS.cmd("f1"), b"{broken")
        for name, (wl, wr) in self.wheels.items():
            router.put(
                KEYS.cmd(name), encode({"t": tick["t"], "tick": tick["tick"], "omega_l": wl, "omega_r": wr})
            )
        return True


def run_world(cfg, wheels, junk=0, camera=True):
    router = MemoryRouter(on_idle=Commander(cfg, wheels, junk, camera))
    router.alive.update(run_graph(cfg, KEYS).needed())
    code = world.run(cfg, router.bus("world"), KEYS)
    return code, router


def test_world_moves_robots_by_their_commands_and_counts_bad_ones():
    cfg = load_config(None, ["sim.duration=1.1", "platoon.followers=2"])
    Ts, r = cfg.mpc.Ts, cfg.robot.r
    ticks = round(cfg.sim.duration / Ts)
    wheels = {"leader": (2.0, 2.0), "f1": (1.0, 1.0), "f2": (0.0, 0.0)}
    code, router = run_world(cfg, wheels, junk=3)
    assert code == 0
    done = decoded(router, KEYS.done)
    assert [d["reason"] for d in done] == ["duration"]
    assert done[0]["tick"] == ticks and done[0]["dropped"] == 3 and done[0]["collisions"] == 0
    start, _ = cfg.layout()
    for i, name in enumerate(robot_names(cfg.platoon.followers)):
        poses = decoded(router, KEYS.world_pose(name))
        # Ground truth at t = 0 and after every substep of every tick.
        assert len(poses) == 1 + ticks * cfg.world.substeps
        end = poses[-1]
        assert end["t"] == pytest.approx(ticks * Ts)
        # Equal wheel speeds: a straight line at r * omega (closed form, not the world's code).
        travelled = r * wheels[name][0] * ticks * Ts
        th = start[i, 2]
        assert end["x"] == pytest.approx(start[i, 0] + travelled * math.cos(th), abs=1e-12)
        assert end["y"] == pytest.approx(start[i, 1] + travelled * math.sin(th), abs=1e-12)
        assert end["theta"] == pytest.approx(th, abs=1e-12)
    assert [m["tick"] for m in decoded(router, KEYS.clock)] == list(range(ticks + 1))
    again = run_world(cfg, wheels, junk=3)[1]
    no_wall = [(k, p) for k, p in router.log if k != KEYS.timing]
    assert [(k, p) for k, p in again.log if k != KEYS.timing] == no_wall


def test_in_lockstep_the_world_waits_for_a_late_command_and_says_whom_it_waits_for():
    # Issue 35, item 9: a lockstep run must not depend on the machine's load.  The world used to
    # fail the run after run.cmd_timeout; it now says whom it waits for, once per tick, and waits.
    cfg = load_config(None, ["sim.duration=0.55", "run.cmd_timeout=0.01"])
    on_time = run_world(cfg, {"leader": (1.0, 1.0), "f1": (0.5, 0.5)})[1]
    commander = Commander(cfg, {"leader": (1.0, 1.0)})

    def late(router: MemoryRouter) -> bool:
        if commander(router):
            return True
        tick = commander.answered
        said = [e for e in decoded(router, KEYS.events) if e["kind"] == "waiting" and e["tick"] == tick]
        if said and not any(c["tick"] == tick for c in decoded(router, KEYS.cmd("f1"))):
            router.put(
                KEYS.cmd("f1"), encode({"t": said[0]["t"], "tick": tick, "omega_l": 0.5, "omega_r": 0.5})
            )
            return True
        return False

    router = MemoryRouter(on_idle=late)
    router.alive.update(run_graph(cfg, KEYS).needed())
    assert world.run(cfg, router.bus("world"), KEYS) == 0
    (done,) = decoded(router, KEYS.done)
    assert done["reason"] == "duration"
    waiting = [e for e in decoded(router, KEYS.events) if e["kind"] == "waiting"]
    assert [(e["tick"], e["robots"]) for e in waiting] == [(k, ["f1"]) for k in range(5)]
    # Apart from the waiting events (machine time) and timing/world, the same bytes as on time.
    machine = (KEYS.timing, KEYS.events, KEYS.cmd("f1"))
    assert [kp for kp in router.log if kp[0] not in machine] == [
        kp for kp in on_time.log if kp[0] not in machine
    ]


def test_a_world_waiting_for_frames_that_never_come_ends_on_the_launchers_stop():
    cfg = load_config(None, ["sim.duration=1.1", "run.cmd_timeout=0.01"])

    def stop_once_waiting(router: MemoryRouter) -> bool:
        if any(e["kind"] == "waiting" for e in decoded(router, KEYS.events)) and not router.published(
            KEYS.stop
        ):
            router.put(KEYS.stop, encode({"reason": "no tick for 10 s: waiting for camera"}))
            return True
        return False

    router = MemoryRouter(on_idle=stop_once_waiting)
    router.alive.update(run_graph(cfg, KEYS).needed())
    assert world.run(cfg, router.bus("world"), KEYS) == 1
    (done,) = decoded(router, KEYS.done)
    # (a stop is handled at the next tick's start)
    assert done["tick"] == 1 and done["reason"] == "stopped: no tick for 10 s: waiting for camera"
    assert decoded(router, KEYS.clock)[-1]["final"]  # every other node ends with it
    waiting = [e for e in decoded(router, KEYS.events) if e["kind"] == "waiting"]
    assert waiting == [{"kind": "waiting", "robots": ["f1", "leader"], "t": 0.0, "tick": 0}]


def test_world_clips_commands_to_the_wheel_limit_and_counts_them():
    limits = ["robot.omega_max=3.0", "mpc.omega_max=3.0", "mpc.omega_min=-3.0"]  # paper.toml gives 2 pi
    cfg = load_config(None, ["sim.duration=0.55", *limits])
    code, router = run_world(cfg, {"leader": (1.0, 1.0), "f1": (3.0 + 1e-10, 9.0)})
    assert code == 0
    timing = decoded(router, KEYS.timing)
    assert [t.get("saturated", {}).get("f1") for t in timing] == [1, 2, 3, 4, 5]  # 9.0 clipped
    assert "leader" not in timing[-1]["saturated"]  # 3 + 1e-10 sits on the bound: not counted
    (done,) = decoded(router, KEYS.done)
    assert done["saturated_commands"] == 5
    end = decoded(router, KEYS.world_pose("f1"))[-1]
    start = decoded(router, KEYS.world_pose("f1"))[0]
    # Wheels at (3 + 1e-10, 3): the heading turns by r/l * 1e-10 * t, all but straight at r * 3.
    travelled = math.dist((start["x"], start["y"]), (end["x"], end["y"]))
    assert travelled == pytest.approx(cfg.robot.r * 3.0 * 0.55, rel=1e-9)


def test_a_brake_request_releases_a_robot_and_the_world_goes_on():
    cfg = load_config(None, ["sim.duration=0.55", "platoon.followers=2"])
    commander = Commander(cfg, {"leader": (1.0, 1.0), "f1": (1.0, 1.0)})  # f2 never commands

    def brake_then_command(router: MemoryRouter) -> bool:
        if commander.answered < 0:  # the launcher's request, as the first tick waits for f2
            router.put(KEYS.brake, encode({"robots": ["f2"], "reason": "node controller-f2 died"}))
        return commander(router)

    router = MemoryRouter(on_idle=brake_then_command)
    router.alive.update(run_graph(cfg, KEYS).needed())
    assert world.run(cfg, router.bus("world"), KEYS) == 0
    (done,) = decoded(router, KEYS.done)
    assert done["reason"] == "duration"
    brakes = [e for e in decoded(router, KEYS.events) if e["kind"] == "brake"]
    assert [e["robots"] for e in brakes] == [["f2"]]
    f2 = decoded(router, KEYS.world_pose("f2"))
    assert f2[0]["x"] == f2[-1]["x"] and f2[0]["y"] == f2[-1]["y"]  # it stands


def test_world_waits_for_every_node_before_the_first_tick():
    cfg = load_config(None, ["sim.duration=1.1"])
    router = MemoryRouter()
    router.alive.update(["camera", "leader", "controller-f1"])  # no recorder
    cfg = load_config(None, ["sim.duration=1.1", "run.startup_timeout=0.1"])
    assert world.run(cfg, router.bus("world"), KEYS) == 1
    (done,) = decoded(router, KEYS.done)
    assert "recorder" in done["reason"] and done["missing"] == ["recorder"]
    # No tick ran: the only clock is the final one, which ends every node that did come.
    assert decoded(router, KEYS.clock) == [{"t": 0.0, "tick": 0, "final": True}]
    assert not router.published(KEYS.world_pose("*"))


# ---------------------------------------------------------------- camera
def truth_script(cfg, ticks: int, speed: float, junk: bool = False):
    """World poses of every substep up to each tick, then the tick: robots driving along +x."""
    Ts, sub = cfg.mpc.Ts, cfg.world.substeps
    names = robot_names(cfg.platoon.followers)
    start, _ = cfg.layout()

    def pose(i, t):
        return encode(
            {
                "t": round(t, 9),
                "x": start[i, 0] + speed * t,
                "y": start[i, 1],
                "theta": 0.0,
                "robot": names[i],
            }
        )

    for tick in range(ticks + 1):
        times = [0.0] if tick == 0 else [(tick - 1) * Ts + (s + 1) * Ts / sub for s in range(sub)]
        batch = [(KEYS.world_poses, poses_payload(t, [pose(i, t) for i in range(len(names))])) for t in times]
        if junk and tick == 2:
            batch.insert(0, (KEYS.world_poses, b"[1, 2]"))
        batch.append((KEYS.clock, clock(tick, Ts, **({"final": True} if tick == ticks else {}))))
        yield batch


def run_camera(cfg, ticks, speed=0.05, junk=False):
    router = MemoryRouter(on_idle=feeder(truth_script(cfg, ticks, speed, junk)))
    assert camera.run(cfg, router.bus("camera"), KEYS) == 0
    return router


def test_camera_delivers_frames_after_their_latency_on_the_pixel_grid():
    cfg = load_config(None, ["camera.noise_pos=0", "camera.noise_theta=0", "platoon.followers=2"])
    ticks, speed = 12, 0.05
    router = run_camera(cfg, ticks, speed, junk=True)
    _, field = cfg.layout()
    px = field[0] / cfg.camera.width_px, field[1] / cfg.camera.height_px
    start, _ = cfg.layout()
    readies = decoded(router, KEYS.camera_ready)
    assert [m["tick"] for m in readies] == list(range(ticks))
    last = readies[-1]
    for i, name in enumerate(robot_names(cfg.platoon.followers)):
        frames = decoded(router, KEYS.camera_pose(name))
        assert last["sent"][name] == len(frames) and last["frames"][name] == frames[-1]["t"]
        # Captured at k / fps, delivered once latency has passed (by the last tick's time).
        due = [
            k / cfg.camera.fps
            for k in range(1000)
            if k / cfg.camera.fps + cfg.camera.latency <= (ticks - 1) * cfg.mpc.Ts + 1e-9
        ]
        assert [f["t"] for f in frames] == pytest.approx(due)
        for f in frames:
            assert abs(f["x"] - (start[i, 0] + speed * f["t"])) <= px[0] / 2 + 1e-9
            assert abs(f["y"] - start[i, 1]) <= px[1] / 2 + 1e-9
    assert last["dropped"] == 1  # the junk pose
    assert run_camera(cfg, ticks, speed, junk=True).log == router.log


# ---------------------------------------------------------------- controller
def frame(name: str, t: float, x: float, y: float, theta: float = 0.0) -> bytes:
    return encode({"t": round(t, 9), "x": x, "y": y, "theta": theta, "robot": name})


def camera_script(cfg, ticks: int, lead_x: float, bad: dict[int, bytes]):
    """Per tick: one frame of f1 and one of the leader (captured 50 ms before), then ready."""
    Ts = cfg.mpc.Ts
    sent = {"f1": 0, "leader": 0}
    batches = 0
    for tick in range(ticks + 1):
        t = round(tick * Ts, 9)
        batch = []
        if tick >= 1:  # no frame before tick 1: the controller must brake, not guess
            tc = t - 0.05
            frames = [frame("f1", tc, 0.3, 0.3), frame("leader", tc, lead_x, 0.3)]
            batch.append((KEYS.camera_poses, poses_payload(t, frames)))
            sent["f1"] += 1
            sent["leader"] += 1
        if tick in bad:  # a message of its own
            batch.append((KEYS.camera_poses, bad[tick]))
            sent["leader"] += 1
        batches += len(batch)
        final = {"final": True} if tick == ticks else {}
        ready = {"t": t, "tick": tick, "frames": {}, "sent": dict(sent), "batches": batches}
        batch.append((KEYS.camera_ready, encode({**ready, **final})))
        yield batch


def run_controller(cfg, ticks, lead_x, bad):
    router = MemoryRouter(on_idle=feeder(camera_script(cfg, ticks, lead_x, bad)))
    buses = {"f1": router.bus("controller-f1")}
    assert controller.run(cfg, buses, KEYS) == 0
    return router


def test_controller_answers_every_ready_with_the_controllers_command():
    cfg = load_config()
    ticks, lead_x = 6, 0.65
    # Unreadable; a frame outside the field.
    bad = {3: b"\x00garbage", 4: poses_payload(0.4, [frame("leader", 0.3, 99.0, 0.3)])}
    router = run_controller(cfg, ticks, lead_x, bad)
    cmds = decoded(router, KEYS.cmd("f1"))
    diags = decoded(router, KEYS.diagnostics("f1"))
    assert [c["tick"] for c in cmds] == [d["tick"] for d in diags] == list(range(ticks))
    assert diags[0]["status"] == "no_observation" and (cmds[0]["omega_l"], cmds[0]["omega_r"]) == (0, 0)
    assert diags[-1]["dropped"] == 1 and diags[-1]["rejected"] == 1
    # The same decisions from the controller alone, fed the same frames (the shell adds nothing).
    ctrl = from_config(cfg)
    ctrl.brake(0.0)
    lead_frames = []
    for tick in range(1, ticks):
        t = round(tick * cfg.mpc.Ts, 9)
        lead_frames.append({"t": round(t - 0.05, 9), "x": lead_x, "y": 0.3})
        lead_xy, used = smooth_frames(lead_frames, cfg.mpc.lead_window)
        step = ctrl.step(
            np.array([0.3, 0.3, 0.0]), lead_xy, now=t, own_t=round(t - 0.05, 9), lead_t=round(t - 0.05, 9)
        )
        assert (cmds[tick]["omega_l"], cmds[tick]["omega_r"]) == tuple(step.omega.tolist())
        assert diags[tick]["feasible"] and diags[tick]["lead_frames"] == used
    assert cmds[-1]["omega_l"] + cmds[-1]["omega_r"] > 0  # the leader is ahead: drive towards it
    # Deterministic: the same bytes again, but for the diagnostics' wall-clock fields.
    assert _same_but_timing(run_controller(cfg, ticks, lead_x, bad), router)


def _same_but_timing(a: MemoryRouter, b: MemoryRouter) -> bool:
    """Commands equal byte for byte; diagnostics equal but for their wall-clock fields."""
    strip = ("solve_ms", "solver_ms", "step_start")

    def view(r):
        return [
            (k, p if "/mpc/" not in k else {x: v for x, v in decode(p).items() if x not in strip})
            for k, p in r.log
        ]

    return view(a) == view(b)


def test_controller_drops_readies_out_of_sequence():
    cfg = load_config()
    script = iter(
        [
            [(KEYS.camera_ready, encode({"t": 0.22, "tick": 2, "frames": {}, "sent": {}}))],
            [(KEYS.camera_ready, b"nope")],
            [(KEYS.camera_ready, encode({"t": 0.0, "tick": 0, "frames": {}, "sent": {}}))],
            [(KEYS.camera_ready, encode({"t": 0.11, "tick": 1, "frames": {}, "sent": {}, "final": True}))],
        ]
    )
    router = MemoryRouter(on_idle=feeder(script))
    assert controller.run(cfg, {"f1": router.bus("controller-f1")}, KEYS) == 0
    (diag,) = decoded(router, KEYS.diagnostics("f1"))
    assert diag["tick"] == 0 and diag["dropped"] == 2


# ---------------------------------------------------------------- recorder
def record(path, script_batches):
    """Run the recorder on ``script_batches`` into ``path``; returns what it read back and slept."""
    cfg = load_config()
    router = MemoryRouter(on_idle=feeder(iter(script_batches)))
    meta = {"config": {"toml_json": json.dumps(cfg.to_dict()), "run": "contract"}}
    slept = []

    def sleep(s: float) -> None:
        slept.append(s)
        if not router.idle():
            time.sleep(s)  # nothing more: the recorder waits out its quiet period for real

    assert recorder.run(cfg, router.bus("recorder"), KEYS, path, meta, sleep=sleep) == 0
    return read_recording(path), slept


def recorder_script():
    pose = encode({"t": 0.0, "x": 0.4, "y": 0.3, "theta": 0.1, "robot": "leader"})
    cmd = encode({"t": 0.0, "tick": 0, "omega_l": 1.0, "omega_r": 1.5})
    done = encode({"t": 0.11, "tick": 1, "reason": "duration"})
    return [
        [(KEYS.world_pose("leader"), pose), (KEYS.cmd("f1"), cmd),
         (KEYS.cmd("f2"), b"x" * (64 * 1024 + 1)), (KEYS.events, b"not json")],
        [(KEYS.done, done)],
    ]  # fmt: skip


def test_recorder_writes_what_it_receives_and_skips_oversized(tmp_path):
    script = recorder_script()
    rec, slept = record(tmp_path / "rec.mcap", script)
    (pose,), (cmd,) = [p for _, p in script[0][:1]], [p for _, p in script[0][1:2]]
    assert not rec.truncated and rec.metadata["config"]["run"] == "contract"
    assert [p for _, _, p in rec.messages[KEYS.cmd("f1")]] == [cmd]
    assert [p for _, _, p in rec.messages[KEYS.world_pose("leader")]] == [pose]
    assert KEYS.cmd("f2") not in rec.messages  # oversized: not recorded
    assert KEYS.events in rec.messages  # not JSON, still recorded as received
    assert rec.channels["foxglove/tf"].schema_name == "foxglove.FrameTransforms"
    assert len(rec.messages.raw("foxglove/tf")) == 1
    assert parse(rec.messages[KEYS.done][0][2], "done") is not None
    assert slept and all(s == recorder.POLL for s in slept)
    # Deterministic: the same messages at the same (sim) log times again.
    again, _ = record(tmp_path / "again.mcap", recorder_script())
    assert dict(again.messages.items()) == dict(rec.messages.items())
