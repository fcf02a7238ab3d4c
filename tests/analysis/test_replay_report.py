"""Recordings as the regression and analysis tool: replay, report, info, the paper's claims."""

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from agents.local import LocalEngine
from platoon.analysis.replay import held_frames, recorded_config, replay
from platoon.config import load_config
from platoon.control.observation import smooth_frames
from platoon.io.recording import read_recording
from platoon.problem.chain import predecessor
from platoon.runtime.launcher import launch

ROOT = Path(__file__).resolve().parents[2]
GOLDEN = sorted((ROOT / "recordings" / "golden").glob("*.mcap"))


def cli(*args, timeout=180):
    return subprocess.run(
        [sys.executable, "-m", "platoon.commands.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=ROOT,
    )


FRESH = ["platoon.followers=2", "sim.duration=5.0", "sim.seed=11"]


@pytest.fixture(scope="module")
def fresh(tmp_path_factory):
    """A lockstep run of two followers, recorded once for the tests of this module."""
    out = tmp_path_factory.mktemp("fresh") / "run.mcap"
    res = LocalEngine(load_config(None, FRESH), record=out).run()
    assert res.ok
    return out


@pytest.mark.slow
def test_golden_recordings_exist_and_replay_exactly():
    assert len(GOLDEN) >= 2 and sum(p.stat().st_size for p in GOLDEN) < 600_000
    for path in GOLDEN:
        out = cli("replay", str(path))
        assert out.returncode == 0, out.stdout + out.stderr
        assert "all commands match" in out.stdout


@pytest.mark.slow
def test_fresh_lockstep_recording_replays_exactly(fresh):
    res = replay(read_recording(fresh))
    cfg = load_config(None, FRESH)
    ticks = round(cfg.sim.duration / cfg.mpc.Ts)
    assert res.matched and res.compared == {f"f{k}": ticks for k in range(1, cfg.platoon.followers + 1)}
    assert max(res.max_error.values()) == 0.0


def rewrite(src: Path, dst: Path, change, metadata=lambda name, md: md):
    """Copy an MCAP file through the mcap library, passing each message through ``change``
    and each metadata record through ``metadata``."""
    with open(src, "rb") as f, open(dst, "wb") as g:
        reader = make_reader(f)
        w = Writer(g)
        w.start()
        schemas, channels = {}, {}
        for schema, channel, msg in reader.iter_messages(log_time_order=False):
            if schema.id not in schemas:
                schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = w.register_channel(
                    channel.topic, channel.message_encoding, schemas[schema.id]
                )
            w.add_message(
                channels[channel.id],
                msg.log_time,
                change(channel.topic, msg.data),
                msg.publish_time,
                msg.sequence,
            )
        for md in reader.iter_metadata():
            w.add_metadata(md.name, metadata(md.name, dict(md.metadata)))
        w.finish()


#: Config keys that came after the first recordings, and the behaviour recordings without them had.
LATER_KEYS = {
    "mpc": {"own_filter": 1.0, "lead_window": 0.0, "back_off": "always", "margin": 0.0},
    "platoon": {"spacing": "constant", "headway": 0.0},
}


@pytest.mark.slow
def test_a_recording_from_before_the_later_keys_replays_with_their_old_behaviour(tmp_path):
    # Record the old behaviour (the paper's loop, constant spacing, no margin) set explicitly,
    # then write the config as recordings of that time had it: without those keys at all.
    over = ["platoon.followers=2", "sim.duration=4.0", "sim.seed=2"] + [
        f"{section}.{key}={value!r}".replace("'", '"')
        for section, keys in LATER_KEYS.items()
        for key, value in keys.items()
    ]
    src = tmp_path / "explicit.mcap"
    assert launch(load_config(None, over), None, over, record=src).ok

    def strip(name, md):
        if name == "config":
            cfg = json.loads(md["toml_json"])
            for section, keys in LATER_KEYS.items():
                for key in keys:
                    del cfg[section][key]
            md["toml_json"] = json.dumps(cfg)
        return md

    old = tmp_path / "old.mcap"
    rewrite(src, old, lambda topic, data: data, strip)
    rec = read_recording(old)
    assert "own_filter" not in rec.config["mpc"] and "spacing" not in rec.config["platoon"]
    res = replay(rec)
    assert res.matched and max(res.max_error.values()) == 0.0
    # Read with today's defaults instead (observer, minimal back-off, a margin), it would not.
    today = replay(
        rec, ["mpc.own_filter=0.3", "mpc.lead_window=0.1", 'mpc.back_off="minimal"', "mpc.margin=0.01"]
    )
    assert not today.matched


@pytest.mark.slow
def test_one_altered_camera_frame_is_found(fresh, tmp_path):
    rec = read_recording(fresh)
    used = [d for d in rec.topic("mpc/f2/diagnostics") if "own_t" in d][20]
    target = round(used["own_t"], 9)
    done = []

    def change(topic, data):
        if topic.endswith("/camera/f2/pose"):
            m = json.loads(data)
            if round(m["t"], 9) == target and not done:
                m["x"] += 0.002
                done.append(m["t"])
                return json.dumps(m).encode()
        return data

    bad = tmp_path / "altered.mcap"
    rewrite(fresh, bad, change)
    assert done
    out = cli("replay", str(bad))
    assert out.returncode == 1
    assert f"first mismatch: f2 at t = {used['t']:.2f} s (tick {used['tick']})" in out.stdout
    # f1 did not see that frame: its commands still match.
    res = replay(read_recording(bad))
    assert {m.robot for m in res.mismatches} == {"f2"} and res.first.tick == used["tick"]


@pytest.mark.slow
def test_what_if_replay_reports_differences(fresh):
    out = cli("replay", str(fresh), "--horizon", "1")
    assert out.returncode == 1 and "first mismatch" in out.stdout
    out = cli("replay", str(fresh), "--set", "mpc.R=[0, 0]", "--tolerance", "100")
    assert out.returncode == 0


@pytest.fixture(scope="module")
def faulty(tmp_path_factory):
    """Frames dropped, late (out of order), broken: what the controller held is not every frame."""
    out = tmp_path_factory.mktemp("faulty") / "run.mcap"
    over = [
        "platoon.followers=2",
        "sim.duration=5.0",
        "sim.seed=4",
        "camera.drop=0.2",
        "camera.spike=0.2",
        "camera.spike_latency=0.2",
        "camera.bad=0.05",
        "camera.burst=0.02",
    ]
    res = LocalEngine(load_config(None, over), record=out).run()
    assert res.ok
    return out


@pytest.mark.slow
def test_rebuilt_frames_are_the_frames_the_controllers_averaged(fresh, faulty):
    # Oracle: the frames each controller says it averaged (lead_frames in its diagnostics).
    for path in [p for p in GOLDEN if "legacy" not in p.name] + [fresh, faulty]:
        rec = read_recording(path)
        cfg = recorded_config(rec)
        ticks = 0
        for me in rec.robots("mpc"):
            pred = predecessor(me)
            held = held_frames(rec, cfg, pred)
            for d in rec.topic(f"mpc/{me}/diagnostics"):
                if "lead_frames" in d:
                    _, used = smooth_frames(held[d["tick"]], cfg.mpc.lead_window)
                    assert used == d["lead_frames"] and held[d["tick"]][-1]["t"] == d["lead_t"], (
                        path,
                        me,
                        d["tick"],
                    )
                    ticks += 1
        assert ticks > 20, path


@pytest.mark.slow
def test_what_if_lead_window_averages_other_frames(faulty):
    rec = read_recording(faulty)
    same = replay(rec, ["mpc.lead_window=0.1"])  # the recorded value: nothing to rebuild
    assert same.matched
    wider = replay(rec, ["mpc.lead_window=0.3"], tolerance=1e9)
    assert wider.missing_frames == 0 and wider.compared == same.compared
    assert wider.max_error["f1"] > 0 and wider.max_error["f2"] > 0  # other frames, other commands
    out = cli("replay", str(faulty), "--set", "mpc.lead_window=0.3")
    assert out.returncode == 1 and "first mismatch" in out.stdout


@pytest.mark.slow
def test_report_metrics_agree_with_an_independent_reading(fresh, tmp_path):
    out = cli("report", str(fresh), "--out", str(tmp_path / "rep"))
    assert out.returncode == 0, out.stderr
    metrics = json.loads((tmp_path / "rep" / "metrics.json").read_text())["followers"]
    pngs = sorted(p.name for p in (tmp_path / "rep").glob("*.png"))
    assert pngs == [
        "f1_input.png",
        "f1_state.png",
        "f2_input.png",
        "f2_state.png",
        "gap.png",
        "plane.png",
        "solve_time.png",
        "string_stability.png",
    ]
    # Independently: the mcap library, raw JSON, by hand.
    poses, cmds = {}, {}
    with open(fresh, "rb") as f:
        for _s, ch, msg in make_reader(f).iter_messages():
            parts = ch.topic.split("/")
            if parts[0] != "platoon":
                continue  # the channels derived for Foxglove
            m = json.loads(msg.data)
            if parts[2] == "world" and parts[-1] == "pose":
                poses.setdefault(parts[3], {})[m["t"]] = (m["x"], m["y"])
            elif parts[2] == "cmd":
                cmds.setdefault(parts[3], []).append((m["omega_l"], m["omega_r"]))
    for me, pred in (("f1", "leader"), ("f2", "f1")):
        gap = min(math.dist(p, poses[pred][t]) for t, p in poses[me].items())
        assert abs(metrics[me]["min_gap_m"] - gap) <= 1e-6
        peak = max(max(abs(a), abs(b)) for a, b in cmds[me])
        assert abs(metrics[me]["max_abs_omega"] - peak) <= 1e-6
    for key in (
        "rms_tracking_error_m",
        "min_gap_m",
        "max_abs_omega",
        "max_abs_domega",
        "omega_overshoot",
        "gap_overshoot_m",
        "infeasible_steps",
        "solve_ms_median",
        "solve_ms_p99",
        "collisions",
    ):
        assert key in metrics["f1"]


@pytest.mark.slow
def test_info_lists_channels_and_config(fresh):
    out = cli("info", str(fresh))
    assert out.returncode == 0
    assert "/cmd/f1" in out.stdout and "duration" in out.stdout and "versions" in out.stdout


@pytest.mark.slow
def test_unreadable_and_truncated_files(fresh, tmp_path):
    out = cli("info", str(tmp_path / "missing.mcap"))
    assert out.returncode == 2 and "cannot read" in out.stderr and "Traceback" not in out.stderr
    junk = tmp_path / "junk.mcap"
    junk.write_text("not an mcap file")
    for cmd in ("info", "replay", "report"):
        extra = ["--out", str(tmp_path / "r")] if cmd == "report" else []
        out = cli(cmd, str(junk), *extra)
        assert out.returncode == 2 and "not an MCAP file" in out.stderr and "Traceback" not in out.stderr
    data = fresh.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    out = cli("info", str(cut))
    assert out.returncode == 0 and "truncated" in out.stderr
    rec = read_recording(cut)
    assert rec.truncated and 0 < len(rec.topic("cmd/f1")) < 45
    out = cli("replay", str(cut))
    assert out.returncode == 0 and "truncated" in out.stderr


def test_a_reader_bug_is_not_called_a_truncated_file(monkeypatch):
    # The reader's own error surfaces; only a file cut short or damaged reads as truncated.
    from platoon.io import recording

    def broken(self, topic):
        raise KeyError("own_t")

    monkeypatch.setattr(recording._Messages, "raw_list", broken)
    with pytest.raises(KeyError, match="own_t"):
        read_recording(GOLDEN[0])


@pytest.mark.slow
def test_paper_claims_hold(tmp_path):
    """R > 0 tames abrupt wheel acceleration (Figs. 7 vs 9); N = 2 cuts the overshoot at the
    leader's deceleration that N = 1 shows (Figs. 9 vs 11)."""
    m = {}
    for name in ("fig6_7", "fig8_9", "fig10_11"):
        cfg_path = ROOT / "configs" / f"paper_{name}.toml"
        res = LocalEngine(load_config(cfg_path), record=tmp_path / f"{name}.mcap").run()
        assert res.ok
        from platoon.analysis.metrics import summary

        m[name] = summary(read_recording(res.recording))["followers"]["f1"]
        assert m[name]["min_gap_m"] >= 0.15 - 1e-3
    assert m["fig8_9"]["max_abs_domega"] < 0.5 * m["fig6_7"]["max_abs_domega"]
    assert m["fig10_11"]["omega_overshoot"] < 0.6 * m["fig8_9"]["omega_overshoot"]


def start_player(*args: str) -> tuple[subprocess.Popen, str]:
    """``platoon replay GOLDEN --publish ARGS`` on a free loopback endpoint; returns it and the endpoint."""
    from platoon.io.bus import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    player = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "platoon.commands.cli",
            "replay",
            str(GOLDEN[0]),
            "--publish",
            *args,
            "--listen",
            endpoint,
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    return player, endpoint


def reap(player: subprocess.Popen) -> None:
    if player.poll() is None:
        player.kill()
        player.wait()


@pytest.mark.slow
def test_publish_plays_a_recording_onto_zenoh(connect_when_up):

    import zenoh

    player, endpoint = start_player("--rate", "4")
    got = []
    try:
        session = connect_when_up(endpoint)
        sub = session.declare_subscriber("platoon/**", zenoh.handlers.FifoChannel(1 << 16))
        out, errs = player.communicate(timeout=60)
        while (s := sub.try_recv()) is not None:
            got.append(str(s.key_expr))
        sub.undeclare()
        session.close()
    finally:
        reap(player)
    assert player.returncode == 0, errs
    n = int(out.split("published ")[1].split()[0])
    assert n > 1000 and len(got) > 0.5 * n
    assert any(k.endswith("/cmd/f1") for k in got)


def test_string_stability_against_a_chain_with_known_errors(tmp_path):
    """Synthetic ground truth: follower k's spacing error is a sine of amplitude k mm."""
    import numpy as np

    from platoon.analysis.metrics import string_stability
    from platoon.io.messages import encode
    from platoon.io.recording import Recorder

    d_safe, eps, run = 0.15, 0.006, "synthetic"
    rec = Recorder(tmp_path / "chain.mcap", {"config": {"toml_json": "{}", "run": run}})
    for step in range(400):
        t = round(step * 0.01, 6)
        x = 1.0 + 0.05 * t
        for k, name in enumerate(["leader", "f1", "f2", "f3"]):
            if k:
                x -= d_safe + eps + 1e-3 * k * np.sin(2 * np.pi * t)
            rec.write(
                f"platoon/{run}/world/{name}/pose",
                encode({"t": t, "x": x, "y": 0.0, "theta": 0.0, "robot": name}),
            )
            if step % 11 == 0:
                rec.write(
                    f"platoon/{run}/cmd/{name}",
                    encode({"t": t, "tick": step // 11, "omega_l": 0.0, "omega_r": 0.0}),
                )
    rec.finish()
    ss = string_stability(read_recording(tmp_path / "chain.mcap"), d_safe, eps, from_t=0.0)
    for k in (1, 2, 3):
        e = ss["errors"][f"f{k}"]
        assert abs(e["peak_m"] - 1e-3 * k) < 2e-5 and abs(e["rms_m"] - 1e-3 * k / np.sqrt(2)) < 2e-5
    assert abs(ss["peak_ratio"]["f2"] - 2.0) < 0.02 and abs(ss["peak_ratio"]["f3"] - 1.5) < 0.02
    assert abs(ss["rms_ratio"]["f3"] - 1.5) < 0.02 and abs(ss["max_peak_ratio"] - 2.0) < 0.02


def test_recorder_derives_transforms_at_most_once_per_tf_period(tmp_path, decode_proto):
    from platoon.io.messages import encode
    from platoon.io.recording import Recorder
    from platoon.io.scene import SceneBuilder

    run = "tfrate"
    scene = SceneBuilder(followers=1, d_safe=0.15, robot_radius=0.035, period=0.055)
    rec = Recorder(tmp_path / "tf.mcap", {}, scene=scene)
    for i in range(9):  # physics substeps of 27.5 ms
        for robot in ("leader", "f1"):
            msg = {"t": round(i * 0.0275, 6), "x": 0.1 * i, "y": 0.0, "theta": 0.0, "robot": robot}
            rec.write(f"platoon/{run}/world/{robot}/pose", encode(msg), msg)
    rec.finish()
    back = read_recording(tmp_path / "tf.mcap")
    info = back.channels["foxglove/tf"]
    assert (info.encoding, info.schema_name, info.schema_encoding) == (
        "protobuf",
        "foxglove.FrameTransforms",
        "protobuf",
    )
    raw_tfs = back.messages.raw("foxglove/tf")
    tfs = [decode_proto(info.schema_name, info.schema, data).transforms[0] for _, data in raw_tfs]
    f1 = [(m.child_frame_id, m.timestamp.nanos) for m in tfs if m.child_frame_id == "f1"]
    assert f1 == [
        ("f1", 0),
        ("f1", 55_000_000),
        ("f1", 110_000_000),
        ("f1", 165_000_000),
        ("f1", 220_000_000),
    ]
    assert len(tfs) == 10 and len(back.topic("world/f1/pose")) == 9
    # The scene and the gap come at the same pace; every scene message decodes with its schema.
    scenes = back.messages.raw("foxglove/scene")
    assert len(scenes) == 5
    scene_info = back.channels["foxglove/scene"]
    last = decode_proto(scene_info.schema_name, scene_info.schema, scenes[-1][1])
    assert sorted(e.id for e in last.entities) == ["f1", "leader"]
    gaps = [m for _, m, _ in back.messages["foxglove/f1/gap"]]
    assert [round(g["gap"], 9) for g in gaps] == [0.0] * 5  # both robots at the same x in this test


@pytest.mark.slow
def test_time_limited_steps_are_counted_and_replayed_apart(tmp_path):
    from platoon.analysis.metrics import summary

    over = ["mpc.horizon=5", "sim.duration=3.0", "platoon.followers=2", "mpc.time_budget=1e-5"]
    res = LocalEngine(load_config(None, over), record=tmp_path / "rushed.mcap").run()
    assert res.ok
    rec = read_recording(res.recording)
    diags = rec.topic("mpc/f1/diagnostics")
    assert all("optimal" in d and d["solver_ms"] >= 0 for d in diags if d.get("feasible"))
    metrics = summary(rec)["followers"]
    rushed = sum(m["suboptimal_steps"] for m in metrics.values())
    assert rushed == sum(
        1 for r in ("f1", "f2") for d in rec.topic(f"mpc/{r}/diagnostics") if d.get("optimal") is False
    )
    assert rushed > 0
    out = replay(rec)
    # Ticks where the budget ran out are compared with the full search apart; the rest match.
    assert out.matched and sum(out.compared.values()) + rushed == sum(
        len(rec.topic(f"cmd/{r}")) for r in ("f1", "f2")
    )


@pytest.mark.slow
def test_the_player_waits_for_a_subscriber_and_loses_nothing(connect_when_up):
    import time

    import zenoh

    clocks = read_recording(GOLDEN[0]).topic("clock")
    player, endpoint = start_player("--rate", "0", "--topics", "*/clock", "--wait-for-subscribers", "20")
    try:
        session = connect_when_up(endpoint)
        time.sleep(1.5)  # the player is up and waiting: nobody listens yet
        sub = session.declare_subscriber("platoon/**", zenoh.handlers.FifoChannel(1 << 16))
        out, errs = player.communicate(timeout=60)
        got = []
        while (s := sub.try_recv()) is not None:
            got.append(s.payload.to_bytes())
        sub.undeclare()
    finally:
        reap(player)
    assert player.returncode == 0, errs
    assert len(got) == len(clocks) > 10  # every tick, though the subscriber came late
