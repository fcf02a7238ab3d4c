"""Who may publish what: an intruder on a run's bus, with and without Zenoh's access control.

The intrusion of issue 16: a process subscribes to a run's clock and, on every tick, puts a
spinning command on ``cmd/f1``.  With the run's access control (the default) an intruder without
credentials cannot connect, and one holding another node's credential (the camera's) connects
but none of its puts reach the world or the recording: the run is the run without it, to the
byte.  Without access control (``run.secure = false``) the same intruder's commands are
recorded, which is what makes this a test.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from platoon.analysis.metrics import summary
from platoon.config import load_config
from platoon.io.bus import free_port, open_client
from platoon.io.recording import read_recording
from platoon.runtime.launcher import launch

pytestmark = pytest.mark.slow

BAD = {"omega_l": 6.0, "omega_r": -6.0}
OVER = ["sim.duration=4.0", "sim.seed=3"]


def run_with_intruder(tmp_path: Path, run: str, over: list[str], credential: str | None):
    """A lockstep run on its own endpoint, with an intruder putting BAD on cmd/f1 every tick.

    ``credential``: the node whose credential the intruder takes from the run's auth folder
    (None: none).  Returns (LaunchResult, intruder log).
    """
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = load_config(None, over)
    out: dict = {}
    record = tmp_path / f"{run}.mcap"
    listening = threading.Event()  # the router is up: the nodes are only starting
    thread = threading.Thread(
        target=lambda: out.update(
            res=launch(
                cfg,
                None,
                over,
                record=record,
                listen=endpoint,
                run_id=run,
                on_router=lambda _: listening.set(),
            )
        )
    )
    log: dict = {"refused_without": None, "connected": False, "puts": 0}
    thread.start()
    try:
        folder = tmp_path / f"{run}.auth"
        assert listening.wait(timeout=30)
        # First without any credential.
        try:
            s = open_client(endpoint)
            log["refused_without"] = False
            session = s
        except zenoh.ZError:
            log["refused_without"] = True
            session = None
        if credential is not None:
            if session is not None:
                session.close()
            cred = json.loads((folder / f"{credential}.json").read_text())
            session = open_client(endpoint, auth=cred)
        if session is None:
            return None, log
        log["connected"] = True

        def inject(sample) -> None:
            tick = json.loads(sample.payload.to_bytes())
            session.put(f"platoon/{run}/cmd/f1", json.dumps({"t": tick["t"], "tick": tick["tick"], **BAD}))
            log["puts"] += 1

        sub = session.declare_subscriber(f"platoon/{run}/clock", inject)
        thread.join(timeout=120)
        sub.undeclare()
        session.close()
    finally:
        thread.join(timeout=120)
    return out["res"], log


def comparable(rec) -> dict:
    """A run's metrics without the solve times (wall-clock, never equal twice)."""
    m = summary(rec)["followers"]
    # NaN (a figure undefined in so short a run, e.g. the path RMS from 5 s on) compares as None.
    same = {n: {k: v for k, v in f.items() if not k.startswith("solve_ms")} for n, f in m.items()}
    return {
        n: {k: None if isinstance(v, float) and math.isnan(v) else v for k, v in f.items()}
        for n, f in same.items()
    }


def test_an_intruder_cannot_command_a_follower(tmp_path):
    clean = launch(load_config(None, OVER), None, OVER, record=tmp_path / "clean.mcap")
    assert clean.ok
    res, log = run_with_intruder(tmp_path, "inj", OVER, credential="camera")
    assert log["refused_without"] is True  # no credential: the router does not let it in
    assert log["connected"] and log["puts"] > 10  # the camera's credential: in, and trying
    assert res.ok, res.returncodes
    rec = read_recording(res.recording)
    cmds = rec.topic("cmd/f1")
    ticks = round(4.0 / 0.11)
    assert len(cmds) == ticks and not any(c["omega_l"] == BAD["omega_l"] for c in cmds)
    base = read_recording(clean.recording)
    assert [(c["tick"], c["omega_l"], c["omega_r"]) for c in cmds] == [
        (c["tick"], c["omega_l"], c["omega_r"]) for c in base.topic("cmd/f1")
    ]
    assert comparable(rec) == comparable(base)
    assert not (tmp_path / "inj.auth").exists()  # the credentials are gone with the run


def test_without_access_control_the_same_intruder_gets_through(tmp_path):
    res, log = run_with_intruder(tmp_path, "open", [*OVER, "run.secure=false"], credential=None)
    assert log["refused_without"] is False and log["puts"] > 10
    cmds = read_recording(res.recording).topic("cmd/f1")
    assert sum(1 for c in cmds if c["omega_l"] == BAD["omega_l"]) > 10


def test_no_password_on_a_command_line_and_none_left_after_a_stop(tmp_path, command_lines):
    rec = tmp_path / "ps.mcap"
    folder = tmp_path / "ps.auth"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "platoon.commands.cli",
            "run",
            "--clock",
            "realtime",
            "--duration",
            "30",
            "--followers",
            "2",
            "--record",
            str(rec),
            "--run-id",
            "ps",
        ],  # fmt: skip
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        deadline = time.monotonic() + 30
        while not (folder / "router.dict").exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert (folder.stat().st_mode & 0o777) == 0o700
        files = sorted(folder.iterdir())
        assert all((f.stat().st_mode & 0o777) == 0o600 for f in files)
        passwords = [line.split(":", 1)[1] for line in (folder / "router.dict").read_text().split()]
        assert len(passwords) >= 6
        # Every node's process is there (the world starts last), not a guess at how long that takes
        # (the recorder's line holds pytest's tmp path, which command_lines leaves out).
        kinds = ("agents camera", "agents leader", "agents controller", "agents world")
        while time.monotonic() < deadline and not all(
            any(k in line for line in command_lines("--run ps")) for k in kinds
        ):
            time.sleep(0.05)
        lines = command_lines()
        assert all(any(k in line for line in lines) for k in kinds), lines
        assert any("--run ps" in line for line in lines)  # the run's nodes are there to look at
        assert not [line for line in lines for p in passwords if p in line]
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=30) == 130
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert not folder.exists()  # gone after Ctrl-C too


def test_no_credentials_left_after_a_failed_run(tmp_path):
    over = ["sim.duration=2.0", "run.startup_timeout=2.0"]
    res = launch(
        load_config(None, over), None, over, record=tmp_path / "fail.mcap", external=("controller-f1",)
    )
    assert not res.ok and "controller-f1" in res.missing
    assert not (tmp_path / "fail.auth").exists()


def test_the_certificates_made_for_a_tls_run_go_with_it_without_access_control_too(tmp_path):
    # Issue 35, item 8: with --listen tls/... and run.secure = false the run's CA and keys stayed
    # in <run>.auth/ (only the credentials' removal removed the folder).
    over = ["sim.duration=1.0", "run.secure=false"]
    res = launch(
        load_config(None, over),
        None,
        over,
        record=tmp_path / "tls.mcap",
        listen=f"tls/127.0.0.1:{free_port()}",
    )
    assert res.ok, res
    assert not (tmp_path / "tls.auth").exists(), list((tmp_path / "tls.auth").rglob("*"))


def test_the_routers_credentials_go_even_when_undeclaring_fails(tmp_path):
    from platoon.io.graph import run_graph
    from platoon.io.messages import Keys
    from platoon.runtime.router import RunRouter

    cfg = load_config(None)
    graph = run_graph(cfg, Keys("sec"))
    router = RunRouter(
        cfg, graph, tmp_path / "r.auth", listen=f"tls/127.0.0.1:{free_port()}", tls_dir=None, external=(),
        done=lambda: None,
    )  # fmt: skip
    assert (tmp_path / "r.auth").exists() and list((tmp_path / "r.auth").rglob("key.pem"))
    router.session.close()  # undeclaring on a closed session raises
    router.close()
    assert not (tmp_path / "r.auth").exists()
