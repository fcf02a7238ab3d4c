"""platoon export --format rosbag2, read back by two independent readers: mcap-ros2-support and rosbags."""

from __future__ import annotations

import math
import subprocess
import sys

import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader

from agents.local import LocalEngine
from platoon.config import load_config
from platoon.io.recording import read_recording
from platoon.shipped import resolve_config

pytestmark = pytest.mark.slow


def _ns(stamp) -> int:
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def test_a_k3_run_as_rosbag2_reads_back(tmp_path):
    cfg = load_config(resolve_config("obstacles"), ["sim.duration=4.0"])  # K = 3, three obstacles
    res = LocalEngine(cfg, run_id="bag", record=tmp_path / "run.mcap").run()
    assert res.ok
    bag = tmp_path / "bag"
    cmd = [
        sys.executable,
        "-m",
        "platoon.commands.cli",
        "export",
        str(tmp_path / "run.mcap"),
        "--format",
        "rosbag2",
    ]
    out = subprocess.run([*cmd, "--out", str(bag)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert (bag / "metadata.yaml").exists() and (bag / "bag.mcap").exists()
    rec = read_recording(tmp_path / "run.mcap")
    ticks = len(rec.topic("clock"))
    robots = ["leader", "f1", "f2", "f3"]

    # mcap-ros2-support: every message decodes from the bag's ros2msg schemas.
    decoded: dict[str, int] = {}
    with open(bag / "bag.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        encodings = {s.encoding for s in reader.get_summary().schemas.values()}
        for _, channel, _, _msg in reader.iter_decoded_messages():
            decoded[channel.topic] = decoded.get(channel.topic, 0) + 1
    assert encodings == {"ros2msg"}

    # rosbags: the topics, their counts, and the poses against the recording's ground truth.
    with AnyReader([bag]) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
        poses = [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages(
            connections=[c for c in reader.connections if c.topic == "/f2/pose"])]  # fmt: skip
        statics = [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages(
            connections=[c for c in reader.connections if c.topic == "/tf_static"])]  # fmt: skip
    assert counts == decoded
    expected = {"/clock", "/tf", "/tf_static", "/platoon/scene"}
    expected |= {f"/{r}/{leaf}" for r in robots for leaf in ("pose", "odom", "wheels", "camera_pose")}
    expected |= {f"/{r}/plan" for r in robots[1:]}
    assert set(counts) == expected
    assert counts["/clock"] == counts["/tf"] == counts["/f2/pose"] == ticks and counts["/tf_static"] == 1
    assert counts["/f2/camera_pose"] == len(rec.topic("camera/f2/pose"))
    assert [t.child_frame_id for t in statics[0].transforms] == [
        "field",
        "obstacle_0",
        "obstacle_1",
        "obstacle_2",
    ]
    truth = {round(p["t"] * 1e9): p for p in rec.topic("world/f2/pose")}
    for p in (poses[0], poses[-1]):
        want = truth[_ns(p.header.stamp)]
        assert (p.pose.position.x, p.pose.position.y) == (want["x"], want["y"])
        assert 2 * math.atan2(p.pose.orientation.z, p.pose.orientation.w) == pytest.approx(
            want["theta"], abs=1e-12
        )
    assert _ns(poses[-1].header.stamp) == round(rec.topic("clock")[-1]["t"] * 1e9)
