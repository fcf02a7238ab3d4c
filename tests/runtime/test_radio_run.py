"""The radio in real runs (issue 27): plans sent, delivered by each link's model, used, recorded, replayed."""

import pytest

from agents.local import LocalEngine
from platoon.analysis.export import tables
from platoon.analysis.metrics import summary
from platoon.analysis.replay import replay
from platoon.config import load_config
from platoon.io.recording import read_recording
from platoon.problem.chain import robot_names
from platoon.problem.radio import Radio
from platoon.runtime.launcher import launch

pytestmark = pytest.mark.slow


def run(tmp_path, over, name):
    """A real lockstep run with ``over`` that ends well: (config, recording)."""
    cfg = load_config(None, over)
    res = LocalEngine(cfg, record=tmp_path / f"{name}.mcap").run()
    assert res.ok, res.returncodes
    return cfg, read_recording(res.recording)


def test_the_camera_topology_starts_no_radio_and_sends_no_plan(tmp_path):
    cfg, rec = run(tmp_path, ["platoon.followers=2", "sim.duration=2.0"], "camera")
    assert cfg.platoon.topology == "camera" and not cfg.listening()
    assert not [t for t in rec.messages if "/radio/" in t]
    assert "radio" not in rec.nodes
    assert not any("fallback" in d for d in rec.topic("mpc/f2/diagnostics"))


def test_lossy_late_plans_arrive_as_each_links_draws_say_and_the_emergency_stop_stays_safe(tmp_path):
    """K = 3, the emergency stop at 6 s, predecessor + leader plans over links losing 30 % and 0.2 s late."""
    over = [
        "platoon.followers=3",
        "leader.profile=emergency_stop",
        "platoon.topology=predecessor_leader",
        "radio.loss=0.3",
        "radio.latency=0.2",
        "sim.duration=9.0",
        "sim.seed=3",
    ]
    cfg, rec = run(tmp_path, over, "lossy")
    assert rec.nodes["radio"]["kind"] == "radio"
    # Everything the radio delivered, recomputed from the recorded plans by the link model alone.
    names = robot_names(3)
    sent = {n: {p["tick"]: p for p in rec.topic(f"radio/plan/{n}")} for n in ("leader", "f1", "f2")}
    assert not rec.topic("radio/plan/f3")  # no one hears f3
    oracle = Radio(cfg.links(), names, cfg.sim.seed, cfg.mpc.Ts)
    readies = sorted((r for r in rec.topic("radio/ready") if not r.get("final")), key=lambda r: r["tick"])
    assert [r["tick"] for r in readies] == list(range(len(readies)))
    for ready in readies:
        n = ready["tick"]
        for s in ("leader", "f1", "f2"):
            if n - 1 in sent[s] and sent[s][n - 1]["plan"] is not None:
                oracle.send(sent[s][n - 1])
        want = oracle.deliver(n)
        got = ready["plans"]
        assert {r: [(p["robot"], p["tick"]) for p in v] for r, v in got.items()} == {
            r: [(p["robot"], p["tick"]) for p in v] for r, v in want.items()
        }, n
        assert all(p["tick"] <= n - 2 for v in got.values() for p in v)  # 0.2 s: two ticks at least
    # As a table: one row per plan delivered, each at least the 0.2 s of latency old.
    plans = tables(rec)["plans"]
    assert len(plans["age_s"]) == sum(len(v) for r in readies for v in r["plans"].values())
    assert min(plans["age_s"]) >= 0.2 and set(plans["receiver"]) == {"f1", "f2", "f3"}
    lost = readies[-1]["lost"] / readies[-1]["sent"]
    assert 0.2 < lost < 0.4, lost
    s = summary(rec)
    shares = {f: m["fallback_share"] for f, m in s["followers"].items()}
    assert all(0 < v < 1 for v in shares.values()), shares
    for f in ("f1", "f2", "f3"):
        used = [d for d in rec.topic(f"mpc/{f}/diagnostics") if d.get("fallback") is False]
        assert used and all(cfg.mpc.Ts <= d["plan_age"] <= cfg.radio.max_age + 1e-9 for d in used)
    assert s["ground_truth"]["min_robot_distance_m"] >= cfg.mpc.d_safe
    assert min(m["min_gap_m"] for m in s["followers"].values()) >= cfg.mpc.d_safe
    out = replay(rec)
    assert not out.mismatches and all(n > 0 for n in out.compared.values()), out.mismatches[:3]
    # Without the plans it held, the replay cannot match: they were used.
    assert replay(rec, ["platoon.topology=camera"]).mismatches


def test_a_robot_of_its_own_list_hears_only_whom_it_names(tmp_path):
    """camera topology, and f2 alone hears the leader: only the leader sends; f2 has no plan of f1."""
    over = ["platoon.followers=2", "sim.duration=2.0", 'robots.f2.radio.listen=["leader"]']
    cfg, rec = run(tmp_path, over, "listen")
    assert cfg.listening() == {"f2": ("leader",)}
    assert rec.topic("radio/plan/leader") and not rec.topic("radio/plan/f1")
    plans = [r["plans"] for r in rec.topic("radio/ready") if r["plans"]]
    assert plans and all(set(p) == {"f2"} for p in plans)
    f2 = rec.topic("mpc/f2/diagnostics")
    assert f2 and all(d["fallback"] for d in f2)  # its predecessor's plan: never heard
    assert not any("fallback" in d for d in rec.topic("mpc/f1/diagnostics"))


def test_a_sender_that_dies_never_holds_up_a_lockstep_tick(tmp_path, faults):
    """predecessor topology, brake: f1's controller killed at tick 10; the radio goes on, f2 falls back."""
    import signal

    over = ["platoon.followers=3", "platoon.topology=predecessor", "run.on_failure=brake", "sim.duration=4.0"]
    over.append("run.controllers_per_process=1")  # f1 alone in its process
    cfg = load_config(None, over)
    fault = faults.At("controller-f1", signal.SIGKILL, 10, cfg.mpc.Ts)
    res = launch(cfg, None, over, record=tmp_path / "dead.mcap", on_spawn=fault.spawn, on_tick=fault.tick)
    assert fault.sent is not None and res.failed == ["controller-f1"]
    assert res.done is not None and res.done["reason"] == "duration"  # every tick, to the end
    rec = read_recording(res.recording)
    readies = [r for r in rec.topic("radio/ready") if not r.get("final")]
    assert sorted(r["tick"] for r in readies) == list(range(len(readies))) and readies[-1]["missing"] == 0
    last = max(p["tick"] for p in rec.topic("radio/plan/f1"))
    f2 = {d["tick"]: d for d in rec.topic("mpc/f2/diagnostics")}
    # f1's plans age past radio.max_age: f2 falls back from then on, and keeps deciding.
    stale = last + 1 + int(cfg.radio.max_age / cfg.mpc.Ts + 1e-9)
    assert all(f2[k]["fallback"] for k in f2 if k > stale) and max(f2) == ticks(cfg) - 1
    assert summary(rec)["ground_truth"]["min_robot_distance_m"] >= cfg.mpc.d_safe


def ticks(cfg):
    return int(round(cfg.sim.duration / cfg.mpc.Ts))
