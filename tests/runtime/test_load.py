"""Lockstep under load: the same bytes beside busy processes, and every message sent recorded.

Issue 35, items 9 and 11: a lockstep run must not depend on the machine's load while every node
is alive, and a recording once lost messages under load (the recorder ended with its backlog
unwritten).  Here the run is made beside two busy processes per CPU, its recorder stopped for
2 s near the end, and compared with the same run on a quiet machine; each node's own count of
what it sent (the last line of its log) is checked against the recorder's count of what it
wrote, by the launcher (``LaunchResult.unrecorded``) and here.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import threading

import pytest

from platoon.analysis.identity import differences
from platoon.config import load_config
from platoon.io.bus import read_sent, sent_line
from platoon.io.graph import cores
from platoon.io.recording import read_recording, recorded_counts
from platoon.runtime.launcher import launch, unrecorded
from platoon.runtime.supervisor import outcome

pytestmark = pytest.mark.slow

OVER = ["platoon.followers=4", "sim.duration=8.0", "sim.seed=4", "platoon.topology=predecessor"]


def _sent(logs) -> dict[str, int]:
    total: dict[str, int] = {}
    for path in logs.glob("*.log"):
        for counts in read_sent(path.read_text()).values():
            for key, n in counts.items():
                total[key] = total.get(key, 0) + n
    return total


class HoldRecorder:
    """``on_spawn``/``on_tick``: the recorder stopped (SIGSTOP) at ``tick`` for ``hold`` seconds.

    Resumed at the run's final tick at the latest, before the launcher ends the run's nodes:
    the recorder then has a backlog to write after the run is over (a stopped node is killed).
    """

    def __init__(self, tick: int, end: int, Ts: float, hold: float) -> None:
        self.t, self.end, self.hold = tick * Ts - 1e-9, end * Ts - 1e-9, hold
        self.procs: dict = {}
        self.timer: threading.Timer | None = None
        self.pid = 0

    def spawn(self, procs) -> None:
        self.procs.update(procs)

    def tick(self, t: float) -> None:
        if self.timer is None and t >= self.t:
            self.pid = self.procs["recorder"].pid
            os.kill(self.pid, signal.SIGSTOP)
            self.timer = threading.Timer(self.hold, self.resume)
            self.timer.start()
        elif self.timer is not None and t >= self.end:
            self.timer.cancel()
            self.resume()

    def resume(self) -> None:
        try:
            os.kill(self.pid, signal.SIGCONT)
        except ProcessLookupError:
            pass


def test_a_loaded_machine_and_a_stalled_recorder_change_no_byte_and_lose_no_message(tmp_path):
    cfg = load_config(None, OVER)
    quiet = launch(cfg, None, OVER, record=tmp_path / "quiet.mcap")
    assert quiet.ok and quiet.unrecorded == {}, (quiet.done, quiet.failed, quiet.unrecorded)
    spinners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2 * cores())]
    ticks = round(cfg.sim.duration / cfg.mpc.Ts)
    hold = HoldRecorder(tick=ticks - 25, end=ticks, Ts=cfg.mpc.Ts, hold=2.0)
    try:
        loaded = launch(
            cfg, None, OVER, record=tmp_path / "loaded.mcap", on_spawn=hold.spawn, on_tick=hold.tick
        )
    finally:
        for p in spinners:
            p.kill()
            p.wait()
        if hold.timer is not None:
            hold.timer.join()
    assert hold.timer is not None, "the recorder was never stopped"
    assert loaded.ok and loaded.unrecorded == {}, (loaded.done, loaded.failed, loaded.unrecorded)
    a, b = read_recording(tmp_path / "quiet.mcap"), read_recording(tmp_path / "loaded.mcap")
    assert not differences(a, b), differences(a, b)[:3]
    # What every node said it sent is what the recorder wrote, key by key (nothing else came).
    for name in ("quiet", "loaded"):
        sent, written = _sent(tmp_path / f"{name}.logs"), recorded_counts(tmp_path / f"{name}.mcap")
        assert written is not None and sent and sent == written, (name, sent, written)
    cmd = next(k for k in sent if k.endswith("/cmd/f1"))
    assert sent[cmd] == ticks


def test_a_message_a_node_sent_that_the_recording_lacks_fails_the_run_in_one_line(tmp_path):
    over = ["platoon.followers=1", "sim.duration=1.0"]
    cfg = load_config(None, over)
    res = launch(cfg, None, over, record=tmp_path / "r.mcap", run_id="lost")
    assert res.ok and res.unrecorded == {}
    # The same file, and the logs of a controller that sent three commands more than it holds.
    logs = tmp_path / "copy.logs"
    shutil.copytree(tmp_path / "r.logs", logs)
    log = logs / "controller-f1.log"
    (mine,) = read_sent(log.read_text()).values()
    key = "platoon/lost/cmd/f1"
    log.write_text(log.read_text() + sent_line("controller-f1", {**mine, key: mine[key] + 3}))
    res.unrecorded = unrecorded(logs, tmp_path / "r.mcap")
    assert res.unrecorded == {key: 3}
    code, line = outcome(cfg, res)
    assert code == 1 and "\n" not in line and "the recording lacks 3 messages" in line and "cmd/f1 3" in line


def test_a_viewer_up_before_the_recorder_waits_for_it_to_say_anything(tmp_path):
    # Found by the check above in make test-faults: nothing waits for the viewer, so its first
    # messages (what it is, its address) could go out before the recorder listened, and the
    # recording lacked them.  Real Zenoh: the viewer on a router, the recorder's token late.
    import time

    from agents.viewer import serve
    from platoon.io.bus import ZenohBus, free_port, open_client, open_router
    from platoon.io.live import LiveServer
    from platoon.io.messages import Keys, encode

    keys, endpoint = Keys("vw"), f"tcp/127.0.0.1:{free_port()}"
    router = open_router(endpoint)
    got: list[str] = []
    sub = router.declare_subscriber(keys.all, lambda s: got.append(str(s.key_expr)))
    server = LiveServer("127.0.0.1", 0, "test")
    viewer = ZenohBus(endpoint, "viewer", keys)
    viewer.announce = encode({"node": "viewer", "kind": "viewer"})
    out: dict = {}
    thread = threading.Thread(
        target=lambda: out.update(code=serve(load_config(None, []), viewer, keys, server))
    )
    thread.start()
    other = open_client(endpoint)
    try:
        deadline = time.monotonic() + 10
        alive: list = []
        while not alive and time.monotonic() < deadline:  # the viewer is up (its token)
            alive = [
                r for r in router.liveliness().get(keys.alive("viewer"), timeout=1.0) if r.ok is not None
            ]
        assert alive
        time.sleep(0.5)  # the fault's span: up, with no recorder yet
        assert got == [], got  # nothing said before the recorder listens
        token = other.liveliness().declare_token(keys.alive("recorder"))
        while keys.viewer not in got and time.monotonic() < deadline:
            time.sleep(0.01)
        assert got == [keys.node("viewer"), keys.viewer], got
        other.put(keys.done, encode({"t": 0.0, "tick": 0, "reason": "duration"}))
        thread.join(timeout=10)
        assert out.get("code") == 0
        token.undeclare()
    finally:
        thread.join(timeout=5)
        viewer.close()
        server.stop()
        other.close()
        sub.undeclare()
        router.close()
