"""Fixtures shared by the tests."""

import os
import time

import numpy as np
import pytest


@pytest.fixture
def rng():
    """The random generator of the randomised solver tests (fixed seed)."""
    return np.random.default_rng(12345)


@pytest.fixture
def command_lines():
    """``command_lines(marker=None)``: the command lines of this machine's other processes
    (pytest's own left out), those holding ``marker`` only if one is given."""
    import os
    from pathlib import Path

    def lines(marker: str | None = None) -> list[str]:
        found = []
        for pid in os.listdir("/proc"):
            if not pid.isdigit() or int(pid) == os.getpid():
                continue
            try:
                cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
            except OSError:
                continue
            if "pytest" not in cmd and (marker is None or marker in cmd):
                found.append(cmd)
        return found

    return lines


@pytest.fixture
def connect_when_up():
    """``connect(endpoint)``: a client session once a router listens there; closed afterwards."""
    from platoon.io.bus import open_client

    sessions = []

    def connect(endpoint: str, tries: int = 100):
        for _ in range(tries):
            try:
                session = open_client(endpoint)
            except Exception:  # noqa: BLE001 - not listening yet
                time.sleep(0.05)
                continue
            sessions.append(session)
            return session
        raise AssertionError(f"no router on {endpoint}")

    yield connect
    for session in sessions:
        if not session.is_closed():
            session.close()


@pytest.fixture
def decode_proto():
    """``decode(schema_name, descriptor_set_bytes, payload)``: the protobuf message it holds.

    Decodes with the descriptor the channel carries (a FileDescriptorSet), not with any class
    of ours, so it checks what a reader of the recording or the live view gets.
    """
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    pools: dict[bytes, descriptor_pool.DescriptorPool] = {}

    def decode(name: str, descriptor: bytes, payload: bytes):
        pool = pools.get(descriptor)
        if pool is None:
            pool = pools[descriptor] = descriptor_pool.DescriptorPool()
            files = descriptor_pb2.FileDescriptorSet.FromString(descriptor)
            for f in files.file:
                pool.Add(f)
        cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(name))
        return cls.FromString(payload)

    return decode


@pytest.fixture
def watch_foxglove():
    """``watch(url, seconds, until=None)``: what a Foxglove client sees, subscribed to every channel.

    A plain WebSocket client speaking the Foxglove protocol (subprotocol ``foxglove.sdk.v1``):
    returns ``{"channels": {topic: advertised channel}, "messages": {topic: [(log_ns, payload)]},
    "times": [server time ns], "statuses": [status messages]}``, until ``until(seen)`` holds,
    ``seconds`` pass or the server goes.
    """
    import json
    import struct

    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    def watch(url: str, seconds: float, until=None) -> dict:
        channels, messages, times, topics = {}, {}, [], {}
        subscribed: set[int] = set()
        statuses: list[dict] = []
        seen = {"channels": channels, "messages": messages, "times": times, "statuses": statuses}
        with connect(url, subprotocols=["foxglove.sdk.v1"], open_timeout=10) as ws:
            end = time.monotonic() + seconds
            while time.monotonic() < end and not (until is not None and until(seen)):
                try:
                    frame = ws.recv(timeout=0.2)
                except TimeoutError:
                    continue
                except ConnectionClosed:
                    break
                if isinstance(frame, str):
                    msg = json.loads(frame)
                    if msg.get("op") == "advertise":
                        subs = []
                        for ch in msg["channels"]:
                            channels[ch["topic"]] = ch
                            topics[ch["id"]] = ch["topic"]
                            # Subscribe once per channel (a repeated subscription id is an error).
                            if ch["id"] not in subscribed:
                                subscribed.add(ch["id"])
                                subs.append({"id": ch["id"], "channelId": ch["id"]})
                        if subs:
                            ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                    elif msg.get("op") == "status":
                        statuses.append(msg)
                    if msg.get("op") == "status" and "Unknown channel ID" in msg.get("message", ""):
                        # The SDK server records a channel for a client only after queueing its
                        # advertisement, so a subscription that comes back at once can find it
                        # unknown; ask again.
                        ch_id = int(msg["message"].rsplit(":", 1)[1])
                        time.sleep(0.01)
                        ws.send(
                            json.dumps(
                                {"op": "subscribe", "subscriptions": [{"id": ch_id, "channelId": ch_id}]}
                            )
                        )
                elif frame[0] == 1:  # message data: subscription id, log time, payload
                    sub_id, log_ns = struct.unpack_from("<IQ", frame, 1)
                    messages.setdefault(topics[sub_id], []).append((log_ns, bytes(frame[13:])))
                elif frame[0] == 2:  # server time
                    times.append(struct.unpack_from("<Q", frame, 1)[0])
        return seen

    return watch


#: Loaded by every Python process of a run through PYTHONPATH (the ``faults`` fixture): in a
#: node, SIGUSR1 exits with code 1 and SIGUSR2 with code 0, and a node named in
#: ``PLATOON_TEST_CRASH`` exits 1 as it starts.  A node forked by the fork server never starts
#: an interpreter: in the fork server, the title each node takes arms it.  No hook of the
#: package's own.
SITECUSTOMIZE = """
import os, signal


def _arm(cmd):
    if "agents.zygote" in cmd:  # the fork server: arm each node it forks, once it is named
        import setproctitle

        real = setproctitle.setproctitle

        def title(text, real=real):
            real(text)
            _arm(text.split(" "))

        setproctitle.setproctitle = title
        return
    if "agents" not in cmd:
        return
    i = cmd.index("agents")
    kind = cmd[i + 1] if len(cmd) > i + 1 else ""
    robot = cmd[cmd.index("--robot") + 1] if "--robot" in cmd else ""
    name = f"{kind}-{robot}" if robot else kind
    signal.signal(signal.SIGUSR1, lambda *a: os._exit(1))
    signal.signal(signal.SIGUSR2, lambda *a: os._exit(0))
    if name in os.environ.get("PLATOON_TEST_CRASH", "").split(";"):
        os._exit(1)


_arm(open("/proc/self/cmdline", "rb").read().decode(errors="replace").split("\\0"))
"""


class FaultAt:
    """``on_spawn``/``on_tick`` pair: send ``sig`` to node ``name`` once the run reaches ``tick``.

    The fault comes at a tick the run reports, never after a sleep from a process's spawn.
    """

    def __init__(self, name: str, sig: int, tick: int, Ts: float) -> None:
        self.name, self.sig, self.t = name, sig, tick * Ts - 1e-9
        self.procs: dict = {}
        self.sent: float | None = None  # time.monotonic() of the signal
        self.sent_t: float | None = None  # the sim time it was sent at

    def spawn(self, procs) -> None:
        self.procs.update(procs)

    def tick(self, t: float) -> None:
        import os

        if self.sent is None and t >= self.t:
            os.kill(self.procs[self.name].pid, self.sig)
            self.sent, self.sent_t = time.monotonic(), t


@pytest.fixture
def faults(tmp_path, monkeypatch):
    """The fault injector on the nodes' path: ``faults.At(name, sig, tick, Ts)`` sends a signal
    at a tick, ``faults.crash(name, ...)`` makes those nodes crash as they start."""
    import os

    where = tmp_path / "inject"
    where.mkdir()
    (where / "sitecustomize.py").write_text(SITECUSTOMIZE)
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(where), os.environ.get("PYTHONPATH", "")]))

    class Faults:
        At = FaultAt

        @staticmethod
        def crash(*names: str) -> None:
            monkeypatch.setenv("PLATOON_TEST_CRASH", ";".join(names))

    return Faults


@pytest.fixture
def background_run(tmp_path):
    """``start(overrides, run_id, **launch_kwargs)``: a run on a free loopback endpoint in a
    thread, for a test to play the other end.

    The returned object has ``endpoint``, ``thread``, ``result()`` (the LaunchResult, after
    joining the thread) and ``credential(node)`` (the path of the node's credential file, once the
    run has made it).  Its recording is ``tmp_path/<run_id>.mcap``.
    """
    import threading

    from platoon.config import load_config
    from platoon.io.bus import free_port
    from platoon.runtime.launcher import launch

    class Background:
        def __init__(self, overrides, run_id: str, **kwargs) -> None:
            self.endpoint = f"tcp/127.0.0.1:{free_port()}"
            self.run_id = run_id
            self.out: dict = {}
            cfg = load_config(None, overrides)
            record = tmp_path / f"{run_id}.mcap"
            args = dict(record=record, listen=self.endpoint, run_id=run_id, **kwargs)
            self.thread = threading.Thread(
                target=lambda: self.out.update(res=launch(cfg, None, overrides, **args))
            )
            self.thread.start()

        def credential(self, node: str, timeout: float = 30.0):
            path = tmp_path / f"{self.run_id}.auth" / f"{node}.json"
            deadline = time.monotonic() + timeout
            while not path.exists() and time.monotonic() < deadline:
                time.sleep(0.05)
            return path

        def result(self, timeout: float = 60.0):
            self.thread.join(timeout=timeout)
            return self.out["res"]

    return Background


@pytest.fixture
def run_local():
    """``run(cfg) -> (LaunchResult, summary)``: ``cfg`` on the one-process engine, its file kept in memory."""
    from agents.local import LocalEngine
    from platoon.analysis.metrics import summary

    def run(cfg):
        res = LocalEngine(cfg, record=False).run()
        assert res.ok, (res.done, res.failed, res.returncodes)
        return res, summary(res.kept)

    return run


def pytest_configure(config):
    """Compile the solver's kernels once, here, before the test workers start (pytest-xdist).

    On a fresh clone every worker's first solve would compile them at once, each; in this
    process they compile once (two processes side by side, as a run does) and the workers load
    them from the cache.  A worker (``workerinput``) has nothing to do.
    """
    if hasattr(config, "workerinput"):
        return
    import os
    import random

    # The fault matrix's cells of this session (tests/runtime/test_fault_matrix.py): drawn afresh,
    # the same in every worker (they inherit this environment), printed in the header.
    os.environ.setdefault("PLATOON_FAULT_SEED", str(random.SystemRandom().randrange(1_000_000)))
    import subprocess
    import sys

    from platoon.runtime.processes import COMPILE, kernels_cached

    if not kernels_cached():
        warms = [subprocess.Popen([sys.executable, "-c", code]) for code in COMPILE]
        for w in warms:
            w.wait()


def pytest_report_header(config):
    """The fault matrix's seed: ``PLATOON_FAULT_SEED=N make test`` draws the same cells again."""
    import os

    return f"fault matrix: PLATOON_FAULT_SEED={os.environ.get('PLATOON_FAULT_SEED', '22')}"


@pytest.fixture(scope="session")
def ros2_sdk_cache(tmp_path_factory):
    """A message cache for zenoh-ros2-sdk, made offline: its repositories from rosbags' definitions.

    The SDK clones ROS 2's message repositories with git (checking out ``jazzy``) into
    ``ZENOH_ROS2_SDK_CACHE``; here each is a local git repository of ``<pkg>/msg/<Type>.msg``
    files written from rosbags' Jazzy type store, so the SDK finds them without a network.
    """
    import subprocess

    from platoon.io.ros2 import STORE

    repos = {
        "rcl_interfaces": ["builtin_interfaces", "rosgraph_msgs"],
        "common_interfaces": ["std_msgs", "geometry_msgs", "sensor_msgs", "nav_msgs", "visualization_msgs"],
        "geometry2": ["tf2_msgs"],
    }
    root = tmp_path_factory.mktemp("zenoh_ros2_sdk")
    who = {
        "GIT_AUTHOR_NAME": "t",
        "GIT_AUTHOR_EMAIL": "t@t",
        "GIT_COMMITTER_NAME": "t",
        "GIT_COMMITTER_EMAIL": "t@t",
    }
    for repo, packages in repos.items():
        for msgtype in STORE.fielddefs:
            pkg, kind, name = msgtype.split("/")
            if pkg in packages and kind == "msg":
                path = root / repo / pkg / "msg" / f"{name}.msg"
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_text(STORE.gendefhash(msgtype, {}, ros_version=2)[0])
        for cmd in (["init", "-q", "-b", "jazzy"], ["add", "-A"], ["commit", "-q", "-m", "from rosbags"]):
            subprocess.run(["git", *cmd], cwd=root / repo, check=True, env={**os.environ, **who})
    return root
