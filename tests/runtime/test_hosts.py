"""A follower's controller on another host: two network namespaces joined by a veth pair.

Host A (127.0.5.1) runs the platoon with ``--listen`` and ``--external controller-f1``; host B
(127.0.5.2) starts that controller by hand with the command ``platoon run`` printed.  Only
loopback-range addresses, in namespaces this test makes and removes; nothing touches the
machine's own interfaces.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
import uuid

import pytest

from platoon.analysis.replay import replay
from platoon.io.recording import read_recording

HOST_A, HOST_B = "127.0.5.1", "127.0.5.2"
CAN_NETNS = os.geteuid() == 0 and shutil.which("ip") is not None
# The one skip the project allows (issue 12): without root and iproute2 there are no namespaces.
pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not CAN_NETNS, reason="needs root and iproute2 to make network namespaces"),
]


def sh(*args: str) -> None:
    subprocess.run(args, check=True, capture_output=True, timeout=20)


@pytest.fixture
def two_hosts():
    """Namespaces (a, b) with a veth pair between them; removed afterwards, whatever happens."""
    tag = uuid.uuid4().hex[:6]
    a, b = f"plA{tag}", f"plB{tag}"
    va, vb = f"va{tag}", f"vb{tag}"
    made = []
    try:
        for ns in (a, b):
            sh("ip", "netns", "add", ns)
            made.append(ns)
        sh("ip", "link", "add", va, "netns", a, "type", "veth", "peer", "name", vb, "netns", b)
        for ns, dev, addr in ((a, va, HOST_A), (b, vb, HOST_B)):
            run = ("ip", "netns", "exec", ns)
            sh(*run, "ip", "link", "set", "lo", "up")
            sh(*run, "ip", "addr", "add", f"{addr}/24", "dev", dev)
            sh(*run, "ip", "link", "set", dev, "up")
            sh(*run, "sysctl", "-q", "-w", "net.ipv4.conf.all.route_localnet=1")
            sh(*run, "sysctl", "-q", "-w", f"net.ipv4.conf.{dev}.route_localnet=1")
            # 127.0.0.0/8 is all local by default: keep only 127.0.0.1, so 127.0.5.x goes on the wire.
            sh(*run, "ip", "route", "del", "local", "127.0.0.0/8", "dev", "lo", "table", "local")
            sh(*run, "ip", "route", "replace", "local", "127.0.0.1", "dev", "lo", "table", "local")
        yield a, b
    finally:
        for ns in made:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=20)


def in_ns(ns: str, *args: str, **kwargs) -> subprocess.Popen:
    return subprocess.Popen(
        ["ip", "netns", "exec", ns, sys.executable, "-m", "platoon.commands.cli", *args],
        start_new_session=True,
        **kwargs,
    )


def printed_join_command(launcher: subprocess.Popen, out) -> str:
    """The ``platoon node controller ...`` line the run prints, once it has (within 30 s)."""
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and launcher.poll() is None:
        lines = [line.strip() for line in out.read_text().splitlines()]
        command = next((line for line in lines if line.startswith("platoon node controller")), None)
        if command is not None:
            return command
        time.sleep(0.1)
    raise AssertionError(out.read_text())


def end(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, 15)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, 9)
            proc.wait()


@pytest.mark.parametrize("link", ["tcp", "tls"])
def test_a_controller_on_another_host_joins_the_run(two_hosts, tmp_path, link):
    """Over tcp with the run's credentials, and over tls with per-run certificates as well."""
    a, b = two_hosts
    t0 = time.monotonic()
    port = 7447 + os.getpid() % 1000
    run_id = f"hosts-{uuid.uuid4().hex[:6]}"
    endpoint = f"{link}/{HOST_A}:{port}"
    record = tmp_path / "hosts.mcap"
    out = tmp_path / "run.out"
    with open(out, "w") as sink:
        launcher = in_ns(
            a,
            "run",
            "--listen",
            endpoint,
            "--run-id",
            run_id,
            "--external",
            "controller-f1",
            "--duration",
            "4",
            "--record",
            str(record),
            stdout=sink,
            stderr=subprocess.STDOUT,
        )
    node = None
    try:
        # The join command the run prints, run as printed (on host B).
        command = printed_join_command(launcher, out)
        assert f"--connect {endpoint}" in command and f"--run {run_id}" in command
        assert "--auth " in command  # the run's credential for it (a file path, no password)
        assert ("--tls-dir " in command) == (link == "tls")
        node = in_ns(b, *command.split()[1:], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        assert launcher.wait(timeout=60) == 0, out.read_text()
        assert node.wait(timeout=30) == 0
    finally:
        end(launcher)
        if node is not None:
            end(node)
    rec = read_recording(record)
    cmds = rec.topic("cmd/f1")
    assert len(cmds) == round(4 / 0.11)
    assert any(c["omega_l"] + c["omega_r"] > 0 for c in cmds)  # it drove
    res = replay(rec)
    assert res.matched and res.compared["f1"] == len(cmds)
    print(f"two-host run ({link}): {time.monotonic() - t0:.1f} s from the namespaces to a replayed recording")


@pytest.mark.parametrize("wrong", ["password", "certificate"])
def test_a_remote_node_with_a_wrong_credential_is_refused_and_named(two_hosts, tmp_path, wrong):
    """A wrong password (tcp), or a certificate of another CA (tls): the router refuses the node,
    which says so (exit 2); the run ends after startup_timeout naming it (exit 1)."""
    import json

    a, b = two_hosts
    port = 7447 + (os.getpid() + 17) % 1000
    run_id = f"wrong-{uuid.uuid4().hex[:6]}"
    link = "tcp" if wrong == "password" else "tls"
    endpoint = f"{link}/{HOST_A}:{port}"
    record = tmp_path / "wrong.mcap"
    out = tmp_path / "run.out"
    with open(out, "w") as sink:
        launcher = in_ns(a, "run", "--listen", endpoint, "--run-id", run_id, "--external", "controller-f1",
                         "--duration", "3", "--record", str(record), "--set", "run.startup_timeout=6",
                         stdout=sink, stderr=subprocess.STDOUT)  # fmt: skip
    node = None
    try:
        command = printed_join_command(launcher, out)
        words = command.split()[1:]
        if wrong == "password":
            bad = tmp_path / "bad.json"
            bad.write_text(json.dumps({"user": "controller-f1", "password": "not-the-one"}))
            words[words.index("--auth") + 1] = str(bad)
        else:
            from platoon.io.tls import make_run_pki

            other = make_run_pki(tmp_path / "other", HOST_A, ["controller-f1"])["controller-f1"]
            words[words.index("--tls-dir") + 1] = str(other)
        node = in_ns(b, *words, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        _, err = node.communicate(timeout=30)
        assert node.returncode == 2 and "cannot connect" in err, err
        assert launcher.wait(timeout=60) == 1, out.read_text()
    finally:
        end(launcher)
        if node is not None:
            end(node)
    assert "controller-f1 did not join" in out.read_text()
