"""A recording's file written by a process of its own (agents/writer.py): the same bytes, nothing lost.

The one-process engine hands its recorder's file to a child process (another core); that child
must write, byte for byte, what the recorder writes itself, finish the file when its parent is
killed, and say why when it cannot write.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from agents.local import LocalEngine
from agents.writer import WriterProcess
from platoon.analysis.metrics import read_summary, summary
from platoon.config import load_config
from platoon.errors import RecordingError
from platoon.io.messages import decode
from platoon.io.recording import Recorder, read_recording
from platoon.io.scene import SceneBuilder
from platoon.runtime.paths import RunPaths

pytestmark = pytest.mark.slow


def _inputs(tmp_path, over):
    """What a run's recorder was given, in order: ("m", key, payload) and ("d", name, record)."""
    seen: list[tuple[str, str, object]] = []
    write, meta = Recorder.write, Recorder.add_metadata

    def spy_write(rec, key, payload, msg=None):
        seen.append(("m", key, payload))
        write(rec, key, payload, msg)

    def spy_meta(rec, name, data):
        seen.append(("d", name, dict(data)))
        meta(rec, name, data)

    Recorder.write, Recorder.add_metadata = spy_write, spy_meta  # type: ignore[method-assign]
    try:
        cfg = load_config("paper", over)
        res = LocalEngine(cfg, record=tmp_path / "inline.mcap").run()
    finally:
        Recorder.write, Recorder.add_metadata = write, meta  # type: ignore[method-assign]
    assert res.ok, res
    return cfg, seen


def _given(cfg, seen, path, apart: bool) -> None:
    """``seen`` written again into ``path``: by a recorder, or by a recorder and a writer process."""
    chunk = min(256, 10 * (cfg.platoon.followers + 1)) * 1024
    metadata = {name: data for kind, name, data in seen if kind == "d" and name == "config"}
    if apart:
        rec = Recorder(None, metadata, apart=WriterProcess(path, cfg.to_dict(), chunk))
    else:
        rec = Recorder(path, metadata, scene=SceneBuilder.for_config(cfg.to_dict()), chunk_size=chunk)
    for kind, name, data in seen:
        if kind == "m":
            try:
                msg = decode(data)
            except ValueError:
                msg = None
            rec.write(name, data, msg)
        elif name != "config":
            rec.add_metadata(name, data)
        rec.flush()
    rec.finish()


def test_the_writer_process_writes_the_bytes_the_recorder_writes_and_the_runs_summary(tmp_path):
    cfg, seen = _inputs(tmp_path, ["platoon.followers=3", "sim.duration=4", "camera.bad=0.2"])
    assert sum(kind == "m" for kind, _, _ in seen) > 500
    _given(cfg, seen, tmp_path / "mine.mcap", apart=False)
    _given(cfg, seen, tmp_path / "apart.mcap", apart=True)
    mine, apart = (tmp_path / "mine.mcap").read_bytes(), (tmp_path / "apart.mcap").read_bytes()
    assert len(apart) > 10_000 and mine == apart
    # It held the run as it wrote it: the summary is that of its file.
    held = read_summary(RunPaths(tmp_path / "apart.mcap").summary)
    assert held is not None and repr(held) == repr(summary(read_recording(tmp_path / "apart.mcap")))


PARENT = """
import os, signal, sys
from agents.writer import WriterProcess
w = WriterProcess(sys.argv[1], {"platoon": {"followers": 1}}, 16 * 1024)
print(w._proc.pid, flush=True)
for i in range(2000):
    w.write("platoon/r/cmd/f1", b'{"t":%.2f,"omega_l":1.0,"omega_r":1.0}' % (i * 0.11))
w.flush()
os.kill(os.getpid(), signal.SIGKILL)
"""


def _alive(pid: int) -> bool:
    """Whether ``pid`` runs (not our child: once it ends, a zombie until whoever adopted it reaps it)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def test_a_killed_parents_file_is_finished_with_what_came_and_no_summary(tmp_path):
    path = tmp_path / "k.mcap"
    proc = subprocess.run(
        [sys.executable, "-c", PARENT, str(path)], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    child = int(proc.stdout.split()[0])
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and _alive(child):
        time.sleep(0.02)  # its own end: it finishes the file on the pipe's end
    if _alive(child):
        os.kill(child, signal.SIGKILL)
        pytest.fail("the writer did not end after its parent was killed")
    rec = read_recording(path)
    assert not rec.truncated and len(rec.topic("cmd/f1")) == 2000
    assert not RunPaths(path).summary.exists()  # the end never came: a part of a run has none


def test_a_writer_that_cannot_write_says_why(tmp_path):
    (tmp_path / "a_file").write_text("")
    w = WriterProcess(tmp_path / "a_file" / "r.mcap", {}, 16 * 1024)
    with pytest.raises(RecordingError, match=r"r\.mcap: its writer process ended with exit 1: .+"):
        for i in range(100_000):  # the child is gone: a write or the finish says so
            w.write("platoon/r/clock", json.dumps({"t": i}).encode())
        w.finish()


def test_the_local_engine_with_its_file_written_apart_holds_nothing_and_summarizes_its_run(tmp_path):
    path = tmp_path / "l.mcap"
    stale = RunPaths(path).summary
    stale.parent.mkdir()
    stale.write_text('{"followers": {"f9": {}}}')  # an earlier run's of this name
    cfg = load_config("paper", ["platoon.followers=2", "sim.duration=3"])
    res = LocalEngine(cfg, record=path, write_apart=True).run()
    assert res.ok and res.kept is None, res
    held = read_summary(stale)
    assert held is not None and list(held["followers"]) == ["f1", "f2"]
    assert repr(held) == repr(summary(read_recording(path)))
