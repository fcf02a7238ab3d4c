"""The ROS 2 bridge of a real run, seen by zenoh-ros2-sdk: an independent client of rmw_zenoh's format."""

from __future__ import annotations

import json
import math
import time

import pytest
import zenoh

from platoon.config import load_config
from platoon.io.bus import make_config
from platoon.io.messages import Keys, encode
from platoon.io.recording import read_recording
from platoon.io.ros2 import topic_key

pytestmark = pytest.mark.slow

TYPES = {
    "/tf": "tf2_msgs/msg/TFMessage",
    "/f1/pose": "geometry_msgs/msg/PoseStamped",
    "/clock": "rosgraph_msgs/msg/Clock",
}


def _ns(stamp) -> int:
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def _yaw(q) -> float:
    return 2 * math.atan2(q.z, q.w)


@pytest.fixture
def sdk(monkeypatch, ros2_sdk_cache):
    """zenoh-ros2-sdk with its message cache made offline; its one session closed after the test.

    The SDK keeps one session and one registry of loaded types per process: both start afresh
    (a registry that outlives its session would not load its types into the next one's store).
    """
    monkeypatch.setenv("ZENOH_ROS2_SDK_CACHE", str(ros2_sdk_cache))
    import zenoh_ros2_sdk
    from zenoh_ros2_sdk import message_registry
    from zenoh_ros2_sdk.session import ZenohSession

    message_registry._registry = None
    yield zenoh_ros2_sdk
    if ZenohSession._instance is not None:
        ZenohSession._instance.session.close()
        ZenohSession._instance = None
    message_registry._registry = None


def test_a_ros2_client_sees_the_run_and_drives_a_follower(background_run, sdk, monkeypatch):
    """The must-show of issue 38 in one run: zenoh-ros2-sdk subscribes, lists, and drives f1."""
    import queue
    import threading

    from zenoh_ros2_sdk.qos import QosDurability, QosProfile

    over = ["platoon.followers=2", "sim.duration=3.0", "run.ros2=0", 'robots.f1.controller.kind="ros2"',
            "run.cmd_timeout=20.0", "controller.step_timeout=20.0"]  # fmt: skip
    run = background_run(over, "ros2-bridge")
    port = _sdk_env(monkeypatch, run)  # what the run prints for rmw_zenoh, here for the SDK
    cred = json.loads(run.credential("ros2-client").read_text())
    got: dict[str, list] = {t: [] for t in TYPES}
    clocks: queue.Queue = queue.Queue()

    def hear(topic: str):
        def take(msg) -> None:
            got[topic].append(msg)
            if topic == "/clock":
                clocks.put(_ns(msg.clock))

        return take

    subs = [
        sdk.ROS2Subscriber(topic=t, msg_type=ty, callback=hear(t), router_ip="127.0.0.1", router_port=port)
        for t, ty in TYPES.items()
    ]
    # Discovery: the bridge's topics, by the SDK's own reading of the tokens (the run waits for
    # f1's ROS controller: the bridge is up, the first tick not yet).
    listed: dict[str, list[str]] = {}
    deadline = time.monotonic() + 30
    while "/f2/plan" not in listed and time.monotonic() < deadline:
        listed = dict(sdk.get_topic_names_and_types(router_ip="127.0.0.1", router_port=port))
    # /tf_static, transient local: a subscriber that comes after it was sent gets it from the cache.
    late: list = []
    kept = QosProfile(durability=QosDurability.TRANSIENT_LOCAL, history_depth=1)
    static = sdk.ROS2Subscriber(topic="/tf_static", msg_type="tf2_msgs/msg/TFMessage", callback=late.append,
                                router_ip="127.0.0.1", router_port=port, qos=kept)  # fmt: skip
    static.close()
    # The ROS credential may not put what is not a ROS command: a forged pose and a forged command.
    rogue = zenoh.open(make_config("client", connect=[run.endpoint], auth=cred))
    rogue.put(topic_key(0, "/f1/pose", TYPES["/f1/pose"]), b"\x00\x01\x00\x00" + bytes(60))
    rogue.put(Keys("ros2-bridge").cmd("f1"), encode({"t": 0.0, "tick": 1, "omega_l": 9.0, "omega_r": 9.0}))
    # f1's ROS controller: each /clock answered with its tick's Twist (the run begins with it).
    pub = sdk.ROS2Publisher(topic="/f1/cmd_vel", msg_type="geometry_msgs/msg/Twist", router_ip="127.0.0.1",
                            router_port=port)  # fmt: skip
    vector = sdk.get_message_class("geometry_msgs/msg/Vector3")
    sent: dict[int, tuple[float, float]] = {}
    done = threading.Event()

    def controller() -> None:
        while not done.is_set():
            try:
                ns = clocks.get(timeout=0.1)
            except queue.Empty:
                continue
            v, w = sent[ns] = _twist(ns)
            pub.publish(linear=vector(x=v, y=0.0, z=0.0), angular=vector(x=0.0, y=0.0, z=w))

    thread = threading.Thread(target=controller, daemon=True)
    thread.start()
    try:
        res = run.result(timeout=120)
        ticks = round(3.0 / 0.11) + 1
        deadline = time.monotonic() + 10  # the bridge's last messages may still be on their way
        while time.monotonic() < deadline and min(len(v) for v in got.values()) < ticks:
            time.sleep(0.01)
    finally:
        done.set()
        thread.join(5)
        rogue.close()
        pub.close()
        for s in subs:
            s.close()
    assert res.ok, (res.done, res.failed)
    print(f"FIGURE ros2: received {', '.join(f'{t} {len(v)}' for t, v in got.items())}")
    assert listed["/f1/pose"] == ["geometry_msgs/msg/PoseStamped"] and listed["/tf"] == [
        "tf2_msgs/msg/TFMessage"
    ]
    assert {"/clock", "/tf_static", "/platoon/scene", "/f1/odom", "/f1/wheels", "/f1/camera_pose"} <= set(
        listed
    )
    assert [[t.child_frame_id for t in m.transforms] for m in late] == [["field"]]

    rec = read_recording(res.recording)
    ticks_ns = [round(c["t"] * 1e9) for c in rec.topic("clock")]
    truth = {
        (p["robot"], round(p["t"] * 1e9)): p
        for r in ("leader", "f1", "f2")
        for p in rec.topic(f"world/{r}/pose")
    }
    # Every tick, in order, once (the subscriptions were in before the run began).
    assert [_ns(m.clock) for m in got["/clock"]] == ticks_ns and len(ticks_ns) == ticks
    assert [_ns(p.header.stamp) for p in got["/f1/pose"]] == ticks_ns
    for p in got["/f1/pose"]:  # the ground truth at each tick, to the bit (no forged pose among them)
        want = truth[("f1", _ns(p.header.stamp))]
        assert (p.pose.position.x, p.pose.position.y) == (want["x"], want["y"])
        assert _yaw(p.pose.orientation) == pytest.approx(want["theta"], abs=1e-12)
    assert len(got["/tf"]) == ticks
    for tf in got["/tf"]:
        assert [t.child_frame_id for t in tf.transforms] == [
            "leader/base_link",
            "f1/base_link",
            "f2/base_link",
        ]
        for t in tf.transforms:
            want = truth[(t.child_frame_id.split("/")[0], _ns(t.header.stamp))]
            assert (t.transform.translation.x, t.transform.translation.y) == (want["x"], want["y"])
    # f1 moved by the Twists: each recorded command is its tick's Twist in wheel speeds (clipped).
    robot = load_config(None, over).for_robot("f1")
    r, l, top = robot.robot.r, robot.robot.l, robot.mpc.omega_max
    cmds = rec.topic("cmd/f1")
    assert len(cmds) == ticks - 1 and all(c["omega_l"] != 9.0 for c in cmds)  # nor the forged one
    for c in cmds:
        v, w = sent[round(c["t"] * 1e9)]
        want = [min(top, max(-top, x)) for x in ((v - 0.5 * l * w) / r, (v + 0.5 * l * w) / r)]
        assert [c["omega_l"], c["omega_r"]] == pytest.approx(want, rel=1e-12, abs=1e-12)
    print(f"FIGURE ros2 driven: {len(cmds)} of {len(cmds)} commands from their tick's Twist")
    assert rec.nodes["f1"]["kind"] == "ros2"
    from platoon.analysis.replay import replay

    assert "driven from ROS 2" in replay(rec).skipped["f1"]


def test_the_command_prints_how_rmw_zenoh_reaches_the_run_and_refuses_what_cannot(tmp_path):
    import subprocess
    import sys

    base = [sys.executable, "-m", "platoon.commands.cli", "run", "-k", "1", "--duration", "1", "--record"]
    ok = subprocess.run(
        [*base, str(tmp_path / "a.mcap"), "--ros2", "5"], capture_output=True, text=True, timeout=120
    )
    assert ok.returncode == 0, ok.stderr
    line = next(x for x in ok.stdout.splitlines() if x.startswith("ROS 2 (domain 5): export "))
    env = "RMW_IMPLEMENTATION=rmw_zenoh_cpp ROS_DOMAIN_ID=5 ZENOH_CONFIG_OVERRIDE="
    assert env + "'connect/endpoints=[\"tcp/127.0.0.1:" in line
    assert 'transport/auth/usrpwd/user="ros2-client"' in line
    for extra, says in (
        (["--engine", "local"], "run.ros2 (--ros2) needs run.engine"),
        ([], "expected a ROS domain"),
    ):
        bad = subprocess.run([*base, str(tmp_path / "b.mcap"), "--ros2", "0" if extra else "300", *extra],
                             capture_output=True, text=True, timeout=60)  # fmt: skip
        assert bad.returncode == 2 and says in bad.stderr and len(bad.stderr.strip().splitlines()) == 1, (
            bad.stderr
        )


def test_without_the_ros2_extra_the_bridge_is_refused_in_one_line(tmp_path):
    import subprocess
    import sys

    code = (
        "import sys; sys.modules['rosbags'] = None; from platoon.commands.cli import main; "
        f"sys.argv = ['platoon', 'run', '--ros2', '0', '--record', {str(tmp_path / 'x.mcap')!r}]; main()"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert "needs rosbags and xxhash (rosbags is missing): pip install 'platoon[ros2]'" in res.stderr


def _twist(ns: int) -> tuple[float, float]:
    """The test's ROS controller: a speed and a turn that change with the tick."""
    n = round(ns / 110_000_000)
    return 0.04 + 0.005 * (n % 7), 0.6 * (-1) ** n


def _sdk_env(monkeypatch, run) -> int:
    """Point the SDK at ``run``'s router with the ROS clients' credential; returns the port."""
    cred = json.loads(run.credential("ros2-client").read_text())
    monkeypatch.setenv(
        "ZENOH_CONFIG_OVERRIDE",
        f'connect/endpoints=["{run.endpoint}"];listen/endpoints=["tcp/127.0.0.1:0"];'
        f'transport/auth/usrpwd/user="{cred["user"]}";transport/auth/usrpwd/password="{cred["password"]}"',
    )
    return int(run.endpoint.rsplit(":", 1)[1])


def test_a_ros_driven_follower_whose_ros_side_is_silent_fails_the_run_naming_it(
    background_run, sdk, monkeypatch
):
    from platoon.runtime.supervisor import outcome

    base = ["platoon.followers=1", "sim.duration=3.0", "run.ros2=0", 'robots.f1.controller.kind="ros2"']
    # No ROS controller at all: the run does not begin (the follower waits for its publisher).
    over = [*base, "run.startup_timeout=3.0"]
    res = background_run(over, "ros2-nobody").result(timeout=60)
    code, line = outcome(load_config(None, over), res)
    assert code == 1 and res.failed == ["controller-f1"], (res.done, res.failed)
    assert "f1: no ROS 2 node publishes /f1/cmd_vel" in line and "run.startup_timeout = 3 s" in line, line
    # A publisher that never publishes: the first tick waits controller.step_timeout for its Twist.
    over = [*base, "controller.step_timeout=1.0", "run.cmd_timeout=5.0"]
    run = background_run(over, "ros2-silent")
    port = _sdk_env(monkeypatch, run)
    pub = sdk.ROS2Publisher(topic="/f1/cmd_vel", msg_type="geometry_msgs/msg/Twist", router_ip="127.0.0.1",
                            router_port=port)  # fmt: skip
    try:
        res = run.result(timeout=60)
    finally:
        pub.close()
    code, line = outcome(load_config(None, over), res)
    assert code == 1 and res.failed == ["controller-f1"], (res.done, res.failed)
    assert "f1: no Twist on /f1/cmd_vel for tick 0 (t = 0 s) within controller.step_timeout = 1 s" in line, (
        line
    )


def test_a_recording_replayed_to_ros_is_what_the_bridge_published(tmp_path, sdk, monkeypatch):
    """``platoon replay --publish --ros2``: the SDK gets every tick's pose of the recording."""
    import threading

    from agents.local import LocalEngine
    from platoon.io.bus import free_port
    from platoon.io.player import play

    cfg = load_config(None, ["platoon.followers=2", "sim.duration=3.0"])
    assert LocalEngine(cfg, run_id="to-ros", record=tmp_path / "r.mcap").run().ok
    rec = read_recording(tmp_path / "r.mcap")
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    out: dict = {}
    player = threading.Thread(
        target=lambda: out.update(
            n=play(rec, rate=0, listen=endpoint, ros2=0, wait_for_subscribers=30, settle=0.2)
        )
    )
    player.start()
    monkeypatch.setenv(
        "ZENOH_CONFIG_OVERRIDE", f'connect/endpoints=["{endpoint}"];listen/endpoints=["tcp/127.0.0.1:0"]'
    )
    got: list = []
    deadline = time.monotonic() + 20
    while True:  # the player's router opens in its thread
        try:
            sub = sdk.ROS2Subscriber(topic="/f1/pose", msg_type=TYPES["/f1/pose"], callback=got.append,
                                     router_ip="127.0.0.1", router_port=port)  # fmt: skip
            break
        except Exception:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)
    player.join(60)
    ticks = [round(c["t"] * 1e9) for c in rec.topic("clock")]
    deadline = time.monotonic() + 10
    while len(got) < len(ticks) and time.monotonic() < deadline:
        time.sleep(0.01)
    sub.close()
    assert out["n"] > 0 and [_ns(p.header.stamp) for p in got] == ticks
    truth = {round(p["t"] * 1e9): p for p in rec.topic("world/f1/pose")}
    for p in got:
        want = truth[_ns(p.header.stamp)]
        assert (p.pose.position.x, p.pose.position.y) == (want["x"], want["y"])
