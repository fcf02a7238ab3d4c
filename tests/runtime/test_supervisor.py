"""The supervisor's last word: a world's done that comes late, or never, after a stop.

A real run router and a real client session; the world is a real process that has exited (as
the world does on a stop request).  Its done is put by the client after a delay: the delay is
the fault under test (a loaded machine delivers the done after the world's exit is seen).
"""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import pytest

from platoon.config import load_config
from platoon.io.bus import open_client
from platoon.io.graph import run_graph
from platoon.io.messages import Keys, encode
from platoon.runtime.router import RunRouter
from platoon.runtime.supervisor import DONE_GRACE, LaunchResult, Supervisor, outcome


@pytest.fixture
def stopped_run(tmp_path):
    """``(supervisor, client)``: a run whose supervisor stopped it for the camera's failure."""
    cfg = load_config(None, ["platoon.followers=1", "run.secure=false"])
    keys = Keys("sv")
    graph = run_graph(cfg, keys)
    auth = tmp_path / "auth"
    router = RunRouter(cfg, graph, auth, listen=None, tls_dir=None, external=(), done=lambda: None)
    world = subprocess.Popen([sys.executable, "-c", "raise SystemExit(1)"])
    world.wait()  # the world has ended as it was asked to stop (exit code 1)
    result = LaunchResult(run="sv", recording=tmp_path / "m.mcap")
    result.failed, result.reason = ["camera"], "node camera died"
    result.ticks = 16  # the run ran 16 ticks before the camera died
    sv = Supervisor(
        cfg, graph, {"world": world}, {}, router.session, keys,
        clock=router.clock, done=router.done, viewer=router.viewer, events=router.events,
        ready=router.ready, result=result, on_tick=None, restart=lambda unit: world, external=(),
    )  # fmt: skip
    sv.tick = 15
    client = open_client(router.endpoint)
    try:
        yield sv, client
    finally:
        client.close()
        router.close()


def test_a_done_that_comes_after_the_worlds_exit_is_taken(stopped_run):
    sv, client = stopped_run
    done = {"t": 1.6, "tick": 16, "reason": "stopped: node camera died"}
    late = threading.Timer(0.6, lambda: client.put(sv.keys.done, encode(done)))
    late.start()
    try:
        sv._last_word(sv.procs["world"])
    finally:
        late.cancel()
    assert sv.result.done is not None and sv.result.done["reason"] == done["reason"]
    assert sv.result.failed == ["camera"]
    code, line = outcome(sv.cfg, sv.result)
    assert code == 1 and "node camera died" in line and "world" not in line.split("(")[0], line


def test_the_last_ticks_before_a_late_done_are_seen_too(stopped_run):
    """The world's final clock and its done came after its exit was seen: ``on_tick`` gets the
    final tick before the run's nodes are ended (tests/runtime/test_load.py holds the recorder
    until then: it was killed, stopped, when the final tick went unseen on a loaded machine)."""
    sv, client = stopped_run
    seen: list[float] = []
    sv.on_tick = seen.append
    done = {"t": 1.6, "tick": 16, "reason": "stopped: node camera died"}

    def late() -> None:
        client.put(sv.keys.clock, encode({"t": 1.6, "tick": 16, "final": True}))
        client.put(sv.keys.done, encode(done))

    timer = threading.Timer(0.3, late)
    timer.start()
    try:
        sv._last_word(sv.procs["world"])
    finally:
        timer.cancel()
    assert sv.result.done is not None and seen == [1.6] and sv.final


def test_a_stopped_world_without_its_done_still_names_the_node_that_failed(stopped_run):
    sv, _ = stopped_run
    start = time.monotonic()
    sv._last_word(sv.procs["world"])
    waited = time.monotonic() - start
    assert DONE_GRACE <= waited < DONE_GRACE + 2.0  # it waited for the done, then gave up
    assert sv.result.done is not None and sv.result.done["reason"] == "stopped: node camera died"
    assert sv.result.failed == ["camera"]
    code, line = outcome(sv.cfg, sv.result)
    assert code == 1 and line.startswith("node camera died (stopped: node camera died)"), line
