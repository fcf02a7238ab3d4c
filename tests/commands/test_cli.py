import json
import math
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

#: Every test here starts real processes.
pytestmark = pytest.mark.slow


def run(*args, timeout=120):
    return subprocess.run(
        [sys.executable, "-m", "platoon.commands.cli", *args], capture_output=True, text=True, timeout=timeout
    )


def test_demo_runs_and_reports(tmp_path):
    figures = tmp_path / "demo.json"
    out = run("demo", "--json", str(figures), "--record", str(tmp_path / "d.mcap"))
    assert out.returncode == 0, out.stderr
    assert "never closer than d_safe" in out.stdout and "f1" in out.stdout
    data = json.loads(figures.read_text())
    assert data["ticks"] == round(data["sim_duration_s"] / 0.11) and data["min_gap_m"] > 0.15
    assert 0 < data["running_s"] < data["wall_time_s"] and data["startup_s"] > 0
    assert data["recording"] == str(tmp_path / "d.mcap") and (tmp_path / "d.mcap").exists()


def test_bench_smoke(tmp_path):
    path = tmp_path / "bench.json"
    out = run("bench", "--cases", "6", "--horizons", "1,2", "--json", str(path))
    assert out.returncode == 0, out.stderr
    rows = json.loads(path.read_text())
    # the horizons asked for, then the default row with four obstacles in reach (N = 2)
    assert [(r["horizon"], r["obstacles"]) for r in rows] == [(1, 0), (2, 0), (2, 4)]
    assert all(r["feasibility_mismatches"] == 0 and r["max_cost_diff"] <= 1e-6 for r in rows)


def test_bench_platoon_smoke(tmp_path):
    """The platoon benchmark on a short real run: every figure it promises is there."""
    path = tmp_path / "platoon.json"
    out = run(
        "bench-platoon",
        "--ks",
        "2",
        "--duration",
        "3",
        "--realtime-duration",
        "2",
        "--groupings",
        "2",
        "--out",
        str(tmp_path / "runs"),
        "--json",
        str(path),
    )
    assert out.returncode == 0, out.stdout + out.stderr
    figs = json.loads(path.read_text())
    assert [(f["clock"], f["controllers_per_process"]) for f in figs] == [("lockstep", 2), ("realtime", 2)]
    for f in figs:
        assert f["ok"] and f["collisions"] == 0
        assert 0 < f["first_tick_s"] < f["total_s"] and f["speed"] > 0
        assert 0 < f["latency_ms_median"] <= f["latency_ms_p99"] < 1000
        kinds = {name.split()[0] for name in f["nodes"]}
        assert {"world", "camera", "recorder", "leader", "controller", "launcher"} <= kinds
        assert all(cpu > 0 for cpu, _ in f["nodes"].values())
    # Realtime runs are paced: 2 s of sim take about 2 s.
    assert all(f["running_s"] > 1.8 for f in figs if f["clock"] == "realtime")
    # ... and watched by the stall probe.
    for f in figs:
        if f["clock"] == "realtime":
            assert (
                isinstance(f["probe_realtime"], bool)
                and math.isfinite(f["probe_max_stall_ms"])  # the probe ran and reported
                and 0 <= f["missed_ticks_in_stalls"] <= f["missed_ticks"]
            )
            assert 0 <= f["missed_ticks_in_stalls"] <= f["missed_ticks"] <= f["deadline_misses"]
    # Two followers in one process: one controller process, named by both robots.
    assert "controller f1,f2" in figs[0]["nodes"]


@pytest.mark.parametrize(
    "args, match",
    [
        (("demo", "--set", "mpc.horizn=2"), "unknown key"),
        (("demo", "/nonexistent.toml"), "cannot read config"),
        (("bench", "--horizons", "x"), "--horizons"),
        (("bench-platoon", "--ks", "0"), "--ks"),
        (("bench-platoon", "--groupings", "two"), "--groupings"),
        (("run", "--controllers-per-process", "-1"), "run.controllers_per_process"),
    ],
)
def test_bad_usage_exits_2_with_one_line(args, match):
    out = run(*args)
    assert out.returncode == 2
    assert match in out.stderr and "Traceback" not in out.stderr


def test_an_external_node_that_never_joins_is_named_within_the_timeout(tmp_path):
    t0 = time.monotonic()
    out = subprocess.run(
        [sys.executable, "-m", "platoon.commands.cli", "run", "--run-id", "nobody",
         "--external", "controller-f1",
         "--duration", "10", "--set", "run.startup_timeout=3", "--record", str(tmp_path / "x.mcap")],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    took = time.monotonic() - t0
    assert out.returncode == 1, out.stdout + out.stderr
    errors = [line for line in out.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "controller-f1 did not join within 3 s" in errors[0], out.stderr
    assert "tcp/127.0.0.1:" in errors[0] and "Traceback" not in out.stderr
    assert "loopback only" in out.stderr  # no --listen: nobody elsewhere could have joined
    # The command to start it elsewhere, complete, and no table of a run that did not run.
    join = [line.strip() for line in out.stdout.splitlines() if line.strip().startswith("platoon node")]
    assert join and "--robot f1" in join[0] and "--run nobody" in join[0] and "--config paper" in join[0]
    assert "run.startup_timeout=3" in join[0] and "RMS err" not in out.stdout
    assert took <= 10.0, took
    print(f"missing node reported {took:.1f} s after launch")


def test_unknown_external_node_is_bad_usage():
    out = run("run", "--external", "controller-f9", "--duration", "1")
    assert out.returncode == 2 and "not a node of this run" in out.stderr and "Traceback" not in out.stderr


def test_configs_lists_the_shipped_configs_and_run_takes_a_name(tmp_path):
    out = run("configs")
    assert out.returncode == 0
    for name in ("paper", "long_chain", "paper_fig6_7", "paper_fig8_9", "paper_fig10_11"):
        assert name in out.stdout
    out = run("run", "paper_fig8_9", "--duration", "1", "--record", str(tmp_path / "fig.mcap"))
    assert out.returncode == 0, out.stderr
    from platoon.io.recording import read_recording

    assert read_recording(tmp_path / "fig.mcap").config["mpc"]["horizon"] == 1
    bad = run("run", "no_such_config", "--duration", "1")
    assert (
        bad.returncode == 2
        and "no shipped config of that name" in bad.stderr
        and "cannot read config" in bad.stderr
    )


def test_metrics_json_is_strict_json_for_a_single_follower(tmp_path):
    golden = ROOT / "recordings" / "golden" / "realtime_k1.mcap"
    out = run("report", str(golden), "--out", str(tmp_path / "rep"))
    assert out.returncode == 0, out.stderr

    def no_constants(name):
        raise AssertionError(f"{name} in metrics.json")

    metrics = json.loads((tmp_path / "rep" / "metrics.json").read_text(), parse_constant=no_constants)
    assert metrics["string_stability"]["max_peak_ratio"] is None  # undefined for one follower
    assert metrics["followers"]["f1"]["min_gap_m"] > 0


@pytest.mark.parametrize("value", ["0", "-1", "65"])
def test_a_run_needs_one_to_64_followers(value):
    out = run("run", "--followers", value, "--duration", "1")
    errors = [line for line in out.stderr.splitlines() if line.strip()]
    assert out.returncode == 2 and len(errors) == 1 and "platoon.followers" in errors[0], out.stderr
    assert "an integer from 1 to 64" in errors[0] and "Traceback" not in out.stderr


@pytest.mark.parametrize("args", [("--followers", "0"), ("--followers", "-1"), ("--duration", "-5")])
def test_demo_checks_its_flags_like_run(args):
    out = run("demo", *args)
    errors = [line for line in out.stderr.splitlines() if line.strip()]
    assert out.returncode == 2 and len(errors) == 1 and "Traceback" not in out.stderr, out.stderr


@pytest.mark.parametrize(
    ("args", "channel"),
    [
        (("maneuvers", "--duration", "15"), "topology"),
        (("--set", "platoon.topology=predecessor", "--followers", "2", "--duration", "4"), "radio/ready"),
    ],
)
def test_demo_runs_maneuvers_and_a_radio_and_records_them(tmp_path, args, channel):
    """The demo is the local engine on the real scenario: whatever a run has, it has."""
    from platoon.io.recording import read_recording

    out = run("demo", *args, "--record", str(tmp_path / "d.mcap"))
    assert out.returncode == 0, out.stderr
    rec = read_recording(tmp_path / "d.mcap")
    assert not rec.truncated and rec.topic(channel) and rec.topic("camera/ready")
    if channel == "topology":  # f3 left at 8 s and f6 joined at the tail at 14 s
        chains = [m["chain"] for m in rec.topic("topology")]
        assert "f3" not in chains[-1] and chains[-1][-1] == "f6", chains


def test_a_used_run_id_is_not_overwritten_without_asking(tmp_path):
    path = tmp_path / "same.mcap"
    first = run("run", "--duration", "1", "--record", str(path))  # processes
    assert first.returncode == 0, first.stderr
    size = path.stat().st_size
    again = run("run", "--engine", "local", "--duration", "1", "--record", str(path))
    assert again.returncode == 2 and "--overwrite" in again.stderr and path.stat().st_size == size
    assert len([line for line in again.stderr.splitlines() if line.strip()]) == 1
    forced = run("run", "--engine", "local", "--duration", "1", "--record", str(path), "--overwrite")
    assert forced.returncode == 0, forced.stderr


def test_an_unknown_leader_profile_is_refused_before_anything_starts(tmp_path):
    t0 = time.monotonic()
    out = run("run", "--set", 'leader.profile="zigzag"', "--record", str(tmp_path / "z.mcap"))
    assert out.returncode == 2 and "leader.profile" in out.stderr and "stop_and_go" in out.stderr
    assert time.monotonic() - t0 < 10 and not (tmp_path / "z.mcap").exists()


def test_a_busy_listen_port_is_one_line(tmp_path):
    import socket

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        out = run(
            "run",
            "--listen",
            f"tcp/127.0.0.1:{port}",
            "--duration",
            "1",
            "--record",
            str(tmp_path / "b.mcap"),
        )
    errors = [line for line in out.stderr.splitlines() if line.strip()]
    assert out.returncode == 2 and len(errors) == 1 and "cannot listen" in errors[0], out.stderr
    assert "Traceback" not in out.stderr and not (tmp_path / "b.mcap").exists()


def at_80_columns(*args, timeout=180):
    import os

    return subprocess.run(
        [sys.executable, "-m", "platoon.commands.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=dict(os.environ, COLUMNS="80"),
    )


@pytest.mark.parametrize(
    "command, units",
    [
        ("run", ["[s]", "[default: the config's"]),
        ("replay", ["[rad/s]", "[s]"]),
        ("demo", ["[s]"]),
        ("bench-platoon", ["[s]"]),
    ],
)
def test_help_shows_its_units_at_80_columns(command, units):
    out = at_80_columns(command, "--help")
    assert out.returncode == 0, out.stderr
    for unit in units:
        assert unit in out.stdout, (command, unit)
    assert max(len(line) for line in out.stdout.splitlines()) <= 80


def test_tables_fit_80_columns_with_their_units(tmp_path):
    rec = tmp_path / "t.mcap"
    figures = tmp_path / "run.json"
    out = at_80_columns(  # the table is the command's, whichever engine ran the run
        "run", "--engine", "local", "--followers", "2", "--duration", "2", "--record", str(rec),
        "--json", str(figures),
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    table = [line for line in out.stdout.splitlines() if line[:1] in "┏┃┡│└"]
    assert len(table) >= 6 and max(len(line) for line in table) <= 80 and "…" not in out.stdout
    for unit in ("[m]", "[ms]", "[rad/s]"):
        assert unit in out.stdout, unit
    assert "infeasible" in out.stdout and "1 follower," not in out.stdout  # "2 followers"
    # --json: the table's figures, strict JSON, per follower.
    data = json.loads(figures.read_text())
    assert set(data["followers"]) == {"f1", "f2"} and data["ok"] is True
    assert data["followers"]["f1"]["min_gap_m"] > 0.15
    # The running phase, first tick to the world's done, apart from the start-up.
    assert 0 < data["startup_s"] and 0 < data["running_s"] < data["wall_time_s"] - data["startup_s"] + 1e-9
    # The solver benchmark's 13 columns become side tables, none cut.
    out = at_80_columns("bench", "--horizons", "1", "--cases", "2", "--repeats", "1")
    assert out.returncode == 0, out.stderr
    assert max(len(line) for line in out.stdout.splitlines()) <= 80 and "…" not in out.stdout
    for head in ("[ms]", "vs", "CPLEX", "dishonest", "(1/2)", "(2/2)"):
        assert head in out.stdout, head
    # replay and info write JSON for scripts too.
    out = at_80_columns("replay", str(rec), "--json", str(tmp_path / "replay.json"))
    assert out.returncode == 0, out.stdout + out.stderr
    assert max(len(line) for line in out.stdout.splitlines()) <= 80
    rep = json.loads((tmp_path / "replay.json").read_text())
    assert rep["matched"] is True and rep["compared"] == {"f1": 18, "f2": 18}
    out = at_80_columns("info", str(rec), "--json", str(tmp_path / "info.json"))
    assert out.returncode == 0, out.stderr
    info = json.loads((tmp_path / "info.json").read_text())
    assert info["run"] == data["run"] and any(t.endswith("/cmd/f1") for t in info["channels"])


RAMMER = """
from platoon.control.protocol import Decision


class Rammer:
    def __init__(self, cfg, robot, rng):
        self.w = cfg.mpc.omega_max

    def decide(self, obs):
        return Decision((self.w, self.w), 0.17, {})
"""


def test_collisions_are_said_on_the_last_line_and_can_fail_the_run(tmp_path):
    # Issue 36, item 7: a run with collisions exited 0 with the count at the end of the table only.
    (tmp_path / "rammer.py").write_text(RAMMER)
    env = {**os.environ, "PYTHONPATH": f"{tmp_path}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    base = ["run", "--engine", "local", "--set", "platoon.followers=1", "--set", "sim.duration=4",
            "--set", 'controller.kind="rammer:Rammer"', "--record", str(tmp_path / "r.mcap")]  # fmt: skip
    cli = [sys.executable, "-m", "platoon.commands.cli"]
    out = subprocess.run([*cli, *base], capture_output=True, text=True, timeout=120, env=env)
    assert out.returncode == 0, out.stdout + out.stderr
    last = out.stdout.strip().splitlines()[-1]
    hits = int(re.search(r"\((\d+) collisions?", last).group(1))
    assert hits > 0 and "collisions: 0" not in last, last
    fail = [*base, "--set", "run.fail_on_collision=true", "--overwrite"]
    out = subprocess.run([*cli, *fail], capture_output=True, text=True, timeout=120, env=env)
    said = out.stderr.strip().splitlines()
    assert out.returncode == 1 and len(said) == 1, out.stdout + out.stderr
    assert f"{hits} collision" in said[0] and "run.fail_on_collision" in said[0]


def test_configs_keys_lists_every_key_a_config_takes():
    # Issue 36, item 7: the config keys were listed nowhere but platoon/config.py.
    from platoon.config import DEFAULT_CONFIG, config_keys, load_config

    out = subprocess.run(
        [sys.executable, "-m", "platoon.commands.cli", "configs", "--keys"],
        capture_output=True, text=True, timeout=60, env={**os.environ, "COLUMNS": "200"},
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    keys = {k["key"]: k for k in config_keys()}
    shown = {line.split("│")[1].strip() for line in out.stdout.splitlines() if line.startswith("│")}
    assert set(keys) <= shown and "robot.omega_max" in keys and keys["robot.omega_max"]["unit"] == "rad/s"
    # Every key of the shipped paper.toml is one of them, and each listed default is the loader's.
    import tomllib

    given = {f"{s}.{k}" for s, body in tomllib.loads(DEFAULT_CONFIG.read_text()).items() for k in body}
    assert given <= set(keys)
    plain = load_config(None, []).to_dict()
    assert keys["sim.duration"]["default"] == "18.0" and "[robots.<name>.<section>]" in out.stdout
    for key in ("mpc.horizon", "platoon.followers"):
        sec, name = key.split(".")
        with pytest.raises(Exception, match=re.escape(keys[key]["range"])):
            load_config(None, [f"{key}=-3"])
        assert sec in plain and name in plain[sec]


GAIN = """
import math
from platoon.control.protocol import Decision

GAIN = 2.0


class Gain:
    def __init__(self, cfg, robot, rng):
        self.p = cfg.mpc_params()

    def decide(self, obs):
        own, lead = obs.latest(obs.robot), obs.latest(obs.predecessor)
        if own is None or lead is None:
            return Decision((0.0, 0.0), 0.17, {})
        d = math.hypot(lead["x"] - own["x"], lead["y"] - own["y"])
        w = max(0.0, min(GAIN * (d - 0.17) / self.p.r, self.p.omega_max))
        return Decision((w, w), 0.17, {})
"""


def test_a_users_module_is_in_the_provenance_and_replay_finds_it_or_says_it_changed(tmp_path):
    # Issue 36, item 4: provenance stopped at the class name; replay without the same PYTHONPATH
    # exited 2; after a one-line change, the mismatch came with nothing saying the code changed.
    import hashlib

    code = tmp_path / "mine"
    code.mkdir()
    (code / "gainctl.py").write_text(GAIN)
    digest = hashlib.sha256((code / "gainctl.py").read_bytes()).hexdigest()
    cli = [sys.executable, "-m", "platoon.commands.cli"]
    env = {**os.environ, "PYTHONPATH": f"{code}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    rec = tmp_path / "g.mcap"
    made = subprocess.run(
        [*cli, "run", "--engine", "local", "--set", "platoon.followers=2", "--set", "sim.duration=3",
         "--set", 'controller.kind="gainctl:Gain"', "--record", str(rec)],
        capture_output=True, text=True, timeout=120, env=env,
    )  # fmt: skip
    assert made.returncode == 0, made.stdout + made.stderr
    info = subprocess.run([*cli, "info", str(rec)], capture_output=True, text=True, timeout=60,
                          env={**os.environ, "COLUMNS": "400"})  # fmt: skip
    assert "f1: gainctl:Gain (platoon" in info.stdout and str(code / "gainctl.py") in info.stdout
    assert f"sha256 {digest[:12]}" in info.stdout
    # Not importable here (no PYTHONPATH): found at its recorded path, and every command matches.
    moved = subprocess.run([*cli, "replay", str(rec)], capture_output=True, text=True, timeout=120)
    assert moved.returncode == 0, moved.stdout + moved.stderr
    assert "loaded from the recorded" in moved.stdout and "all commands match" in moved.stdout
    # One line changed: said before the comparison, then the mismatch.
    (code / "gainctl.py").write_text(GAIN.replace("GAIN = 2.0", "GAIN = 2.5"))
    edited = subprocess.run([*cli, "replay", str(rec)], capture_output=True, text=True, timeout=120)
    assert edited.returncode == 1, edited.stdout + edited.stderr
    said = edited.stdout.index("the code differs from the recording's")
    assert said < edited.stdout.index("replay of") and f"recorded {digest[:12]}" in edited.stdout
