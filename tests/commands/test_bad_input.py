"""Every command, fed bad input: exit 2, one line on stderr, no traceback, nothing left behind.

Table-driven: wrong types, out-of-range numbers, unknown keys and values, unreadable and
unwritable paths, busy ports and unreachable endpoints, for run, node, replay, report, info,
demo, bench, bench-platoon and configs.  Each case runs the real console entry point in a
process of its own; afterwards no process carrying the case's marker may be alive, and none of
the files the case names may exist.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]
GOLDEN = ROOT / "recordings" / "golden" / "lockstep_k2.mcap"
MARK = "badinput"
LANES = 4


@pytest.fixture(scope="module")
def busy_port():
    """A loopback port something already listens on."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        yield s.getsockname()[1]


def cases(tmp: Path, busy: int) -> list[tuple[str, list[str], list[Path]]]:
    """(name, argv, files that must not exist afterwards)."""
    garbage = tmp / "garbage.mcap"
    garbage.write_bytes(b"not an mcap file at all")
    bad_toml = tmp / "bad.toml"
    bad_toml.write_text("[mpc\nhorizon = ")
    folder = tmp / "a_folder"
    folder.mkdir(exist_ok=True)
    rec, out = tmp / "never.mcap", tmp / "never_dir"
    no_cols = tmp / "no_cols.csv"
    no_cols.write_text("time,x,y\n0,0.45,0.3\n1,0.5,0.3\n")
    backwards = tmp / "backwards.csv"
    backwards.write_text("t,x,y\n0,0.45,0.3\n2,0.5,0.3\n1,0.55,0.3\n")
    wp = 'leader.profile="waypoints"'

    run = ["run", "--run-id", MARK, "--record", str(rec)]
    node = ["node", "controller", "--run", MARK, "--robot", "f1"]
    up = f"tcp/127.0.0.1:{busy}"
    return [
        # run: types, ranges, keys, values, paths, ports
        ("run followers text", [*run, "--followers", "abc"], [rec]),
        ("run followers 0", [*run, "--followers", "0"], [rec]),
        ("run followers -1", [*run, "--followers", "-1"], [rec]),
        ("run followers 65", [*run, "--followers", "65"], [rec]),
        ("run duration -5", [*run, "--duration", "-5"], [rec]),
        ("run duration nan", [*run, "--duration", "nan"], [rec]),
        ("run horizon 9", [*run, "--horizon", "9"], [rec]),
        ("run clock", [*run, "--clock", "sometimes"], [rec]),
        ("run seed -1", [*run, "--seed", "-1"], [rec]),
        ("run per process -1", [*run, "--controllers-per-process", "-1"], [rec]),
        ("run unknown section", [*run, "--set", "nosuch.key=1"], [rec]),
        ("run unknown key", [*run, "--set", "mpc.nosuch=1"], [rec]),
        ("run set no =", [*run, "--set", "mpc.horizon"], [rec]),
        ("run set type", [*run, "--set", "mpc.horizon=two"], [rec]),
        ("run leader profile", [*run, "--set", "leader.profile=zigzag"], [rec]),
        ("run controller kind", [*run, "--set", "controller.kind=zigzag"], [rec]),
        ("run controller module", [*run, "--set", "controller.kind=nosuch_module:Ctrl"], [rec]),
        ("run controller no decide", [*run, "--set", "controller.kind=json:JSONDecoder"], [rec]),
        ("run leader function", [*run, "--set", "leader.profile=nosuch_module:path"], [rec]),
        ("run per-robot key", [*run, "--set", "robots.f1.mpc.d_safe=0.2"], [rec]),
        ("run per-robot robot", [*run, "--set", "robots.f7.robot.r=0.02"], [rec]),
        ("run per-robot kind", [*run, "--set", "robots.f1.controller.kind=zigzag"], [rec]),
        ("run start outside", [*run, "--set", "robots.f1.start.x=3.0"], [rec]),
        ("run obstacle radius", [*run, "--set", "world.obstacles=[{x=1,y=1,radius=-0.1}]"], [rec]),
        ("run leader into obstacle", [*run, "--set", "world.obstacles=[{x=0.91,y=0.57,radius=0.02}]"], [rec]),
        ("run waypoints none", [*run, "--set", wp], [rec]),
        ("run waypoints csv missing", [*run, "--set", wp, "--set", f'leader.path="{tmp / "no.csv"}"'], [rec]),
        ("run waypoints csv columns", [*run, "--set", wp, "--set", f'leader.path="{no_cols}"'], [rec]),
        ("run waypoints backwards", [*run, "--set", wp, "--set", f'leader.path="{backwards}"'], [rec]),
        (
            "run waypoints inline",
            [*run, "--set", wp, "--set", "leader.waypoints=[[0, 1, 1], [0, 2, 2]]"],
            [rec],
        ),
        ("run margin", [*run, "--set", "mpc.margin=-0.01"], [rec]),
        ("run spacing", [*run, "--set", "platoon.spacing=elastic"], [rec]),
        ("run backend", [*run, "--set", "mpc.backend=gurobi"], [rec]),
        ("run no config file", [*run, str(tmp / "nosuch.toml")], [rec]),
        ("run config not toml", [*run, str(bad_toml)], [rec]),
        ("run record in /proc", ["run", "--run-id", MARK, "--record", "/proc/x.mcap"], []),
        ("run record a folder", ["run", "--run-id", MARK, "--record", str(folder)], []),
        ("run json in /proc", [*run, "--json", "/proc/x.json"], [rec]),
        ("run json a folder", [*run, "--json", str(folder)], [rec]),
        ("run listen busy", [*run, "--listen", up], [rec]),
        ("run listen not tcp", [*run, "--listen", "udp/127.0.0.1:7447"], [rec]),
        ("run foxglove busy", [*run, "--foxglove", f"127.0.0.1:{busy}"], [rec]),
        ("run foxglove bogus", [*run, "--foxglove", "bogus"], [rec]),
        ("run external", [*run, "--external", "nosuch-node"], [rec]),
        ("run tls-dir without tls", [*run, "--tls-dir", str(folder)], [rec]),
        (
            "run tls-dir lacks files",
            [*run, "--listen", "tls/127.0.0.1:7447", "--tls-dir", str(folder)],
            [rec],
        ),
        ("run unknown flag", [*run, "--nosuch"], [rec]),
        # node: kinds, robots, endpoints, keys
        ("node kind", ["node", "nosuch", "--run", MARK, "--connect", "tcp/127.0.0.1:1"], []),
        (
            "node robot",
            ["node", "controller", "--run", MARK, "--robot", "f9", "--connect", "tcp/127.0.0.1:1"],
            [],
        ),
        ("node endpoint bogus", [*node, "--connect", "bogus"], []),
        ("node endpoint unreachable", [*node, "--connect", "tcp/127.0.0.1:1"], []),
        ("node unknown key", [*node, "--connect", "tcp/127.0.0.1:1", "--set", "mpc.nosuch=1"], []),
        ("node tls without certs", [*node, "--connect", "tls/127.0.0.1:1"], []),
        (
            "node auth missing",
            [*node, "--connect", "tcp/127.0.0.1:1", "--auth", str(tmp / "nosuch.json")],
            [],
        ),
        ("node auth not json", [*node, "--connect", "tcp/127.0.0.1:1", "--auth", str(garbage)], []),
        ("node no run", ["node", "controller", "--robot", "f1", "--connect", "tcp/127.0.0.1:1"], []),
        (
            "node viewer busy",
            [
                "node",
                "viewer",
                "--run",
                MARK,
                "--connect",
                "tcp/127.0.0.1:1",
                "--foxglove",
                f"127.0.0.1:{busy}",
            ],
            [],
        ),  # fmt: skip
        # replay
        ("replay missing", ["replay", str(tmp / "nosuch.mcap")], []),
        ("replay garbage", ["replay", str(garbage)], []),
        ("replay folder", ["replay", str(folder)], []),
        ("replay tolerance", ["replay", str(GOLDEN), "--tolerance", "-1"], []),
        ("replay horizon", ["replay", str(GOLDEN), "--horizon", "0"], []),
        ("replay unknown key", ["replay", str(GOLDEN), "--set", "mpc.nosuch=1"], []),
        ("replay start without publish", ["replay", str(GOLDEN), "--start", "1"], []),
        ("replay end before start", ["replay", str(GOLDEN), "--publish", "--start", "2", "--end", "1"], []),
        ("replay rate", ["replay", str(GOLDEN), "--publish", "--rate", "-2"], []),
        ("replay listen busy", ["replay", str(GOLDEN), "--publish", "--listen", up], []),
        ("replay foxglove busy", ["replay", str(GOLDEN), "--publish", "--foxglove", f"127.0.0.1:{busy}"], []),
        # report, info
        ("report missing", ["report", str(tmp / "nosuch.mcap"), "--out", str(out)], [out]),
        ("report garbage", ["report", str(garbage), "--out", str(out)], [out]),
        ("report out in /proc", ["report", str(GOLDEN), "--out", "/proc/rep"], []),
        ("report no out", ["report", str(GOLDEN)], []),
        ("info missing", ["info", str(tmp / "nosuch.mcap")], []),
        ("info garbage", ["info", str(garbage)], []),
        ("info folder", ["info", str(folder)], []),
        # demo
        ("demo followers 0", ["demo", "--followers", "0"], []),
        ("demo followers -1", ["demo", "--followers", "-1"], []),
        ("demo duration -5", ["demo", "--duration", "-5"], []),
        ("demo followers text", ["demo", "--followers", "x"], []),
        ("demo unknown key", ["demo", "--set", "nosuch.key=1"], []),
        ("demo controller kind", ["demo", "--set", "controller.kind=zigzag"], []),
        ("demo waypoints backwards", ["demo", "--set", wp, "--set", f'leader.path="{backwards}"'], []),
        (
            "sweep controller kind",
            ["sweep", "--grid", 'controller.kind=["hybrid_mpc", "x:Y"]', "--out", str(out)],
            [out],
        ),
        # bench
        ("bench horizons 0", ["bench", "--horizons", "0"], []),
        ("bench horizons 9", ["bench", "--horizons", "9"], []),
        ("bench horizons text", ["bench", "--horizons", "a,b"], []),
        ("bench cases 0", ["bench", "--cases", "0"], []),
        ("bench repeats 0", ["bench", "--repeats", "0"], []),
        ("bench obstacle horizons", ["bench", "--obstacle-horizons", "0"], []),
        ("bench json in /proc", ["bench", "--horizons", "1", "--cases", "1", "--json", "/proc/x.json"], []),
        # bench-platoon
        ("bench-platoon ks 0", ["bench-platoon", "--ks", "0", "--out", str(out)], [out]),
        ("bench-platoon ks text", ["bench-platoon", "--ks", "x", "--out", str(out)], [out]),
        ("bench-platoon duration", ["bench-platoon", "--duration", "0", "--out", str(out)], [out]),
        ("bench-platoon groupings", ["bench-platoon", "--groupings", "0", "--out", str(out)], [out]),
        ("bench-platoon out in /proc", ["bench-platoon", "--ks", "1", "--out", "/proc/bench"], []),
        (
            "bench-platoon json in /proc",
            ["bench-platoon", "--ks", "1", "--out", str(out), "--json", "/proc/x"],
            [out],
        ),
        # sweep
        ("sweep grid not json", ["sweep", "--grid", "mpc.horizon=1,2", "--out", str(out)], [out]),
        ("sweep grid empty", ["sweep", "--grid", "mpc.horizon=[]", "--out", str(out)], [out]),
        ("sweep grid unknown key", ["sweep", "--grid", "mpc.nosuch=[1]", "--out", str(out)], [out]),
        ("sweep grid bad value", ["sweep", "--grid", "mpc.horizon=[1,9]", "--out", str(out)], [out]),
        ("sweep seeds", ["sweep", "--seeds", "5-1", "--out", str(out)], [out]),
        ("sweep seeds text", ["sweep", "--seeds", "some", "--out", str(out)], [out]),
        (
            "sweep fixed and varied",
            ["sweep", "--grid", "mpc.horizon=[1,2]", "--horizon", "2", "--out", str(out)],
            [out],
        ),
        ("sweep metrics", ["sweep", "--metrics", "nosuch", "--out", str(out)], [out]),
        ("sweep jobs 0", ["sweep", "--jobs", "0", "--out", str(out)], [out]),
        ("sweep out in /proc", ["sweep", "--out", "/proc/sweep"], []),
        ("sweep scheduler", ["sweep", "--scheduler", "udp://x", "--out", str(out)], [out]),
        ("sweep no out", ["sweep"], []),
        ("sweep spec not toml", ["sweep", str(bad_toml), "--out", str(out)], [out]),
        # configs, and the app itself
        ("configs extra", ["configs", "extra"], []),
        ("unknown command", ["nosuch"], []),
    ]


def test_every_command_refuses_bad_input_in_one_line(tmp_path, busy_port, command_lines):
    table = cases(tmp_path, busy_port)
    # Four lanes (two cores; some cases only wait for a timeout), each a fork server that
    # imported the command line once (tests/commands/cli_forks.py): every case is still a
    # process of its own, running the real console entry point, its title the command it runs.
    assert len({name for name, _, _ in table}) == len(table)
    env = dict(os.environ, COLUMNS="80")
    lanes = [
        subprocess.Popen(
            [sys.executable, str(Path(__file__).with_name("cli_forks.py"))],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            cwd=tmp_path,
            env=env,
        )  # fmt: skip
        for _ in range(LANES)
    ]

    def one(lane, case):
        name, argv, _ = case
        out, err = tmp_path / f"case{id(case)}.out", tmp_path / f"case{id(case)}.err"
        lane.stdin.write(
            json.dumps({"argv": argv, "cwd": str(tmp_path), "out": str(out), "err": str(err)}) + "\n"
        )
        lane.stdin.flush()
        code = json.loads(lane.stdout.readline())["code"]
        text = err.read_text()
        if code == -9:
            text = "TIMEOUT (killed after 60 s)\n" + text
        result = subprocess.CompletedProcess(argv, code, out.read_text(), text)
        out.unlink()
        err.unlink()
        return name, result

    def lane_of(i):
        return [one(lanes[i], case) for case in table[i::LANES]]

    try:
        with ThreadPoolExecutor(max_workers=LANES) as pool:
            halves = list(pool.map(lane_of, range(LANES)))
    finally:
        for lane in lanes:
            lane.stdin.close()
            lane.wait(timeout=30)
    by_name = {name: res for half in halves for name, res in half}
    results = [(name, by_name[name]) for name, _, _ in table]
    problems = []
    for (name, _, files), (_, p) in zip(table, results):
        lines = [line for line in p.stderr.splitlines() if line.strip()]
        if p.returncode != 2:
            problems.append(f"{name}: exit {p.returncode}: {p.stderr[-300:]}")
        elif len(lines) != 1 or "Traceback" in p.stderr or not lines[0].startswith("error:"):
            problems.append(f"{name}: stderr is not one error line: {p.stderr[-300:]!r}")
        elif len(lines[0]) > 400:
            problems.append(f"{name}: an error line of {len(lines[0])} characters")
        for f in files:
            if f.exists():
                problems.append(f"{name}: left {f} behind")
    assert not problems, "\n".join(problems)
    assert not command_lines(MARK)
    assert not list(tmp_path.glob("**/.platoon-probe-*"))
