"""Foxglove: the live view, the played view, the recorded channels and the shipped layout."""

from __future__ import annotations

import base64
import json
import math
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

from platoon.analysis.replay import replay
from platoon.io.recording import read_recording

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]
FOXGLOVE_TYPES = {"foxglove.SceneUpdate", "foxglove.FrameTransforms"}


def start(*args: str, cwd: Path) -> subprocess.Popen:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen(
        [sys.executable, "-m", "platoon.commands.cli", *args],
        cwd=cwd,
        env=env,
        text=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )


def url_of(proc: subprocess.Popen, timeout: float = 30) -> str:
    """The ``foxglove: ws://...`` line the command prints."""
    deadline = time.monotonic() + timeout
    seen = []
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line and proc.poll() is not None:
            break
        seen.append(line)
        m = re.match(r"foxglove: (ws://\S+)", line.strip())
        if m:
            return m.group(1)
    raise AssertionError("no foxglove line: " + "".join(seen))


def finish(proc: subprocess.Popen, timeout: float = 60) -> tuple[int, str]:
    try:
        out, _ = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return proc.returncode, out


def decode_all(seen: dict, topic: str, decode_proto) -> list:
    ch = seen["channels"][topic]
    assert ch["encoding"] == "protobuf" and ch["schemaEncoding"] == "protobuf"
    descriptor = base64.b64decode(ch["schema"])
    return [decode_proto(ch["schemaName"], descriptor, payload) for _, payload in seen["messages"][topic]]


#: The tests of :func:`live` share one worker (``--dist loadgroup``): one realtime run for all.
LIVE = pytest.mark.xdist_group("foxglove-live")


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    """A realtime run of three followers for 10 s, served to Foxglove, and its recording."""

    where = tmp_path_factory.mktemp("live")
    record = where / "live.mcap"
    proc = start(
        "run",
        "--clock",
        "realtime",
        "--duration",
        "10",
        "--followers",
        "3",
        "--foxglove",
        "127.0.0.1:0",
        "--run-id",
        "live-view",
        "--record",
        str(record),
        cwd=where,
    )
    return proc, record


@LIVE
def test_the_live_view_serves_every_key_and_the_scene(live, watch_foxglove, decode_proto):
    proc, record = live
    url = url_of(proc)
    keys = [
        f"platoon/live-view/{s}"
        for s in ("cmd/f1", "cmd/leader", "world/f1/pose", "mpc/f1/diagnostics", "clock", "camera/ready")
    ]

    def enough(seen) -> bool:  # every key heard from, some scenes, and the sim clock past 2 s
        msgs = seen["messages"]
        return (
            all(msgs.get(k) for k in keys)
            and len(msgs.get("foxglove/scene", [])) >= 5
            and len(msgs.get("foxglove/tf", [])) >= 5
            and max(seen["times"], default=0) > 2e9
        )

    seen = watch_foxglove(url, 12.0, until=enough)
    code, out = finish(proc)
    assert code == 0, out
    types = {ch["schemaName"] for ch in seen["channels"].values()}
    assert FOXGLOVE_TYPES <= types
    run_keys = [t for t in seen["channels"] if t.startswith("platoon/live-view/")]
    for key in keys:
        assert key in run_keys, key
        ch = seen["channels"][key]
        assert ch["encoding"] == "json" and ch["schemaName"].startswith("platoon.")
        counts = {k: len(v) for k, v in seen["messages"].items()}
        assert seen["messages"].get(key), (key, counts, seen["statuses"])  # subscribed, and messages came
        json.loads(seen["messages"][key][-1][1])
    tfs = decode_all(seen, "foxglove/tf", decode_proto)
    assert {t.child_frame_id for m in tfs for t in m.transforms} == {"leader", "f1", "f2", "f3"}
    scenes = decode_all(seen, "foxglove/scene", decode_proto)
    last = scenes[-1]
    assert sorted(e.id for e in last.entities) == ["f1", "f2", "f3", "leader"]
    by_id = {e.id: e for e in last.entities}
    f3 = by_id["f3"]  # the last: nobody's predecessor, so no d_safe circle
    assert f3.cylinders and f3.arrows and f3.spheres  # disc, heading, reference point
    assert len(f3.lines) == 1 and len(f3.lines[0].points) == 3  # its predicted path over N = 2
    assert [len(line.points) for line in by_id["f1"].lines] == [48, 3]  # circle, then path
    assert [len(line.points) for line in by_id["leader"].lines] == [48]  # the d_safe circle
    # The circle: d_safe around its robot (points about the line's pose, at the robot's disc).
    ring, disc = by_id["leader"].lines[0], by_id["leader"].cylinders[0]
    assert (ring.pose.position.x, ring.pose.position.y) == (disc.pose.position.x, disc.pose.position.y)
    assert all(abs(math.hypot(p.x, p.y) - 0.15) < 1e-12 for p in ring.points)  # paper.toml's d_safe
    # The server's clock is the sim time (a 10 s run).
    assert seen["times"] and 2e9 < max(seen["times"]) < 11e9


@LIVE
def test_a_recording_holds_the_sdk_descriptors_and_replays(live, decode_proto):
    proc, record = live
    proc.wait(timeout=60)
    rec = read_recording(record)
    for topic, name in (
        ("foxglove/tf", "foxglove.FrameTransforms"),
        ("foxglove/scene", "foxglove.SceneUpdate"),
    ):
        info = rec.channels[topic]
        assert (info.encoding, info.schema_name, info.schema_encoding) == ("protobuf", name, "protobuf")
        msgs = rec.messages.raw(topic)
        assert msgs and all(decode_proto(name, info.schema, data) is not None for _, data in msgs)
    res = replay(rec)
    assert res.matched and min(res.compared.values()) > 80
    info = subprocess.run(
        [sys.executable, "-m", "platoon.commands.cli", "info", str(record)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert info.returncode == 0
    assert re.search(r"foxglove/scene +│ foxglove.SceneUpdate +│ protobuf", info.stdout), info.stdout


@LIVE
def test_the_player_serves_only_the_chosen_keys_and_times(live, watch_foxglove, decode_proto, tmp_path):
    proc, record = live
    proc.wait(timeout=60)
    player = start(
        "replay",
        str(record),
        "--publish",
        "--foxglove",
        "127.0.0.1:0",
        "--rate",
        "4",
        "--topics",
        "*/cmd/*",
        "--start",
        "2",
        "--end",
        "6",
        cwd=tmp_path,
    )
    url = url_of(player)
    seen = watch_foxglove(url, 4.0)
    code, out = finish(player)
    assert code == 0, out
    topics = set(seen["channels"])
    assert {"platoon/live-view/cmd/f1", "platoon/live-view/cmd/leader"} <= topics
    assert all(t.startswith("foxglove/") or "/cmd/" in t for t in topics), topics
    assert {"foxglove/scene", "foxglove/tf"} <= topics  # the scene comes from the poses anyway
    cmd_times = [ns for ns, _ in seen["messages"]["platoon/live-view/cmd/f1"]]
    assert cmd_times and 2e9 <= min(cmd_times) and max(cmd_times) <= 6e9
    assert decode_all(seen, "foxglove/scene", decode_proto)


@LIVE
def test_the_shipped_layout_fits_every_run(live, tmp_path):
    proc, record = live
    proc.wait(timeout=60)
    other = tmp_path / "other.mcap"
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "platoon.commands.cli",
            "run",
            "--duration",
            "2",
            "--followers",
            "3",
            "--run-id",
            "another",
            "--record",
            str(other),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    layout = json.loads((ROOT / "docs" / "foxglove-layout.json").read_text())
    wanted = set(re.findall(r'"(foxglove/[^"\.]+)', json.dumps(layout)))
    assert {"foxglove/scene", "foxglove/f1/gap", "foxglove/f1/wheels", "foxglove/f1/status"} <= wanted
    for path in (record, other):
        topics = set(read_recording(path).messages)
        assert wanted <= topics, (path, wanted - topics)


def test_a_live_viewer_does_not_change_a_lockstep_run(tmp_path):
    def commands(*extra: str) -> dict:
        path = tmp_path / f"run{len(extra)}.mcap"
        out = subprocess.run(
            [
                sys.executable,
                "-m",
                "platoon.commands.cli",
                "run",
                "--followers",
                "2",
                "--duration",
                "3",
                "--seed",
                "4",
                "--record",
                str(path),
                *extra,
            ],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert out.returncode == 0, out.stdout + out.stderr
        rec = read_recording(path)
        return {
            r: [p for _, _, p in rec.messages[f"platoon/{rec.run}/cmd/{r}"]] for r in ("leader", "f1", "f2")
        }

    plain = commands()
    viewed = commands("--foxglove", "127.0.0.1:0")
    assert plain == viewed and len(plain["f2"]) == round(3 / 0.11)


def test_bad_foxglove_addresses_are_one_line(tmp_path):
    import socket

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        for value, says in (
            (f"127.0.0.1:{port}", "cannot listen"),
            ("127.0.0.1:99999", "HOST:PORT"),
            ("nohost", "HOST:PORT"),
            ("bogus.invalid:1", "cannot listen"),
        ):
            out = subprocess.run(
                [sys.executable, "-m", "platoon.commands.cli", "run", "--foxglove", value],
                capture_output=True,
                text=True,
                timeout=60,
                cwd=tmp_path,
            )
            assert out.returncode == 2, (value, out.stderr)
            lines = out.stderr.strip().splitlines()
            assert len(lines) == 1 and says in lines[0] and "Traceback" not in out.stderr, (value, out.stderr)


@LIVE
def test_a_looping_player_stops_cleanly_on_ctrl_c(live, tmp_path, connect_when_up):
    import signal

    proc, record = live
    proc.wait(timeout=60)
    from platoon.io.bus import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    player = start(
        "replay",
        str(record),
        "--publish",
        "--loop",
        "--rate",
        "0",
        "--listen",
        endpoint,
        "--topics",
        "*/clock",
        cwd=tmp_path,
    )
    session = connect_when_up(endpoint)
    ticks = []
    sub = session.declare_subscriber(
        "platoon/live-view/clock", lambda s: ticks.append(bytes(s.payload.to_bytes()))
    )
    try:
        deadline = time.monotonic() + 20
        while len(ticks) < 300 and time.monotonic() < deadline:  # 92 ticks a pass: it loops
            time.sleep(0.05)
        assert len(ticks) >= 300 and len(set(ticks)) <= 92
        t0 = time.monotonic()
        os.killpg(player.pid, signal.SIGINT)
        code, out = finish(player, timeout=10)
        assert code == 130, out
        assert time.monotonic() - t0 < 5 and "Traceback" not in out
    finally:
        sub.undeclare()
