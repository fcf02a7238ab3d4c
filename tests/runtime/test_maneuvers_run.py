"""Maneuvers in a real run (issue 27): configs/maneuvers.toml, a robot leaving and two joining."""

import math

import pytest

from agents.local import LocalEngine
from platoon.analysis.export import tables
from platoon.analysis.metrics import summary
from platoon.analysis.replay import replay
from platoon.config import load_config
from platoon.io.recording import read_recording

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("topology", ["camera", "predecessor_leader"])
def test_a_robot_leaves_one_joins_at_the_tail_one_cuts_in_and_the_run_replays_exactly(tmp_path, topology):
    """f3 leaves at 8 s, f6 joins at the tail at 14 s, f7 after f1 at 20 s (re-formed at 24 s); 28 s of it.

    With the radio too: each follower uses the plan of its predecessor in force.
    """
    over = ["sim.duration=28.0", f"platoon.topology={topology}"]
    cfg = load_config("maneuvers", over)
    res = LocalEngine(cfg, record=tmp_path / "m.mcap").run()
    assert res.ok, res.returncodes
    rec = read_recording(res.recording)
    # Every change of the chain, announced by the world at its tick, in the config's order.
    topo = sorted(rec.topic("topology"), key=lambda m: m["tick"])
    assert [(m["tick"], tuple(m["chain"])) for m in topo] == cfg.schedule().chains
    assert topo[-1]["chain"] == ["leader", "f1", "f7", "f2", "f4", "f5", "f6"]
    assert tables(rec)["topology"]["chain"][-1] == "leader f1 f7 f2 f4 f5 f6"
    assert not [e for e in rec.topic("world/events") if e.get("kind") == "collision"]
    s = summary(rec)
    assert s["ground_truth"]["min_robot_distance_m"] >= cfg.mpc.d_safe  # any two robots, always
    # The gap to the predecessor in force (the report follows the chain), never under d_safe.
    assert min(m["min_gap_m"] for m in s["followers"].values()) >= cfg.mpc.d_safe
    last = {n: p for n in ("f1", "f2", "f3", "f6", "f7") for p in rec.topic(f"world/{n}/pose")[-1:]}
    assert math.dist((last["f3"]["x"], last["f3"]["y"]), (1.6, 0.95)) < 0.02  # parked where it went
    d_des = cfg.mpc.d_safe + cfg.margin() + cfg.mpc.eps
    for ahead, back in (("f1", "f7"), ("f7", "f2")):  # f7 is in, between f1 and f2
        gap = math.dist((last[ahead]["x"], last[ahead]["y"]), (last[back]["x"], last[back]["y"]))
        assert abs(gap - d_des) < 0.03, (ahead, back, gap)
    # The gap f2 opened (its d_des, recorded) reached 2 d_des + the robot's length, and closed again.
    opened = max(d["d_des"] for d in rec.topic("mpc/f2/diagnostics"))
    assert abs(opened - (2 * d_des + 2 * cfg.world.robot_radius)) < 0.01
    assert rec.topic("mpc/f6/diagnostics")[0]["status"] == "parked"  # until it joined
    if topology != "camera":  # f2 took f7's plans once f7 was its predecessor, and f1's before
        used = {d["tick"]: d.get("plan_tick") for d in rec.topic("mpc/f2/diagnostics")}
        assert used[240] == 239 and s["followers"]["f2"]["fallback_share"] < 0.05
        got = tables(rec)["plans"]
        pairs = set(zip(got["sender"], got["receiver"]))
        assert {("f1", "f2"), ("f7", "f2"), ("f2", "f4"), ("f3", "f4")} <= pairs
    out = replay(rec)
    assert not out.mismatches and not out.missing_frames, out.mismatches[:3]
    assert all(n > 0 for n in out.compared.values())
