"""The node graph: one definition of a run's nodes, the keys they put, serve and take."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from agents.local import LocalEngine
from platoon.config import ConfigError, load_config
from platoon.io.auth import access_control
from platoon.io.graph import auto_grouping, ready_size, run_graph
from platoon.io.messages import Keys

K = Keys("r")


def _rules(graph, node: str) -> dict[str, list[str]]:
    """The access rules' key expressions of ``node``, by what they allow (puts, serves, token)."""
    acl = access_control(graph)
    own = {r["id"]: r["key_exprs"] for r in acl["rules"] if r["id"].startswith(f"{node} ")}
    return {rid.split(" ", 1)[1]: keys for rid, keys in own.items()}


def test_the_radio_may_put_its_ready_only_and_each_sender_its_own_plan():
    """Issue 27's keys in the access rules: written by their own nodes and no other."""
    cfg = load_config("configs/maneuvers.toml", ["platoon.topology=predecessor_leader"])
    g = run_graph(cfg, K)
    assert _rules(g, "radio") == {"puts": [K.radio_ready, K.node("radio")], "serves": [K.radio_ready],
                                  "token": [K.alive("radio")]}  # fmt: skip
    f2 = _rules(g, "controller-f2")["puts"]
    assert K.plan("f2") in f2 and K.plan("f1") not in f2 and K.radio_ready not in f2
    assert K.plan("leader") in _rules(g, "leader")["puts"]
    assert K.topology in _rules(g, "world")["puts"] and K.topology in _rules(g, "world")["serves"]
    assert "recorder puts" not in {r["id"] for r in access_control(g)["rules"]}  # it writes nothing
    # f6 joins at the tail: nobody hears it, so it has no plan key to put.
    assert K.plan("f6") not in g.node("controller-f6").puts and g.putter(K.plan("f6")) == []


def test_a_key_appears_only_in_a_run_that_uses_it():
    g = run_graph(load_config(None, ["platoon.followers=3"]), K, viewer=False)
    assert g.names == [
        "recorder",
        "camera",
        "leader",
        "controller-f1",
        "controller-f2",
        "controller-f3",
        "world",
    ]
    assert g.needed() == g.names[:-1]
    every = {p for n in g.nodes for p in n.puts}
    assert not {K.topology, K.radio_ready, K.plan("leader"), K.plan("f1"), K.viewer} & every
    assert g.putter(K.cmd("f2")) == ["controller-f2"] and g.of_robot("f2") == "controller-f2"
    assert g.putter(K.stop) == ["launcher"] and g.putter(K.camera_ready) == ["camera", "world", "launcher"]
    assert [n.name for n in g.nodes if n.spare] == [
        "leader",
        "controller-f1",
        "controller-f2",
        "controller-f3",
    ]
    with_viewer = run_graph(load_config(None, ["platoon.followers=3"]), K)
    assert with_viewer.node("viewer").spare and "viewer" not in with_viewer.needed()


def test_processes_group_controllers_one_process_per_core():
    assert [auto_grouping(k, cpus=2) for k in (1, 2, 5, 10, 20)] == [1, 1, 3, 5, 10]
    assert auto_grouping(7, cpus=4) == 2 and auto_grouping(3, cpus=1) == 3
    g = run_graph(load_config(None, ["platoon.followers=5"]), K, viewer=False)
    units = g.units(2, skip=("controller-f3",), common=("--run", "r"), extra={"recorder": ("--record", "x")})
    assert [u.label for u in units] == ["recorder", "camera", "leader", "controllers-f1-f2",
                                        "controllers-f4-f5", "world"]  # fmt: skip
    assert units[0].args == ("recorder", "--run", "r", "--record", "x")
    assert units[3].args == ("controller", "--run", "r", "--robot", "f1,f2") and units[3].robots == (
        "f1",
        "f2",
    )


def test_a_radio_ready_over_the_message_limit_is_refused_at_load_in_one_line(tmp_path):
    # Issue 35, item 7: at K = 64, N = 8, predecessor_leader radio/ready was 66,656 bytes, over
    # the 64 KiB limit: unreadable, every listener waited, and the world blamed the radio.
    over = ["platoon.followers=64", "mpc.horizon=8", 'platoon.topology="predecessor_leader"']
    with pytest.raises(ConfigError, match="over the 65536-byte limit of a message") as err:
        run_graph(load_config("long_chain", over), K)
    assert "\n" not in str(err.value)
    exe = str(Path(sys.executable).with_name("platoon"))
    args = [exe, "run", "long_chain", *(a for o in over for a in ("--set", o))]
    out = subprocess.run(args, capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr
    assert "radio/ready" in out.stderr and len(out.stderr.strip().splitlines()) == 1
    assert not list(tmp_path.rglob("*.mcap"))  # refused before anything ran
    run_graph(load_config("long_chain", ["platoon.followers=64", 'platoon.topology="predecessor"']), K)


def test_the_bound_on_radio_ready_holds_what_a_run_sends():
    """An independent reading: the largest radio/ready of a real run is within the bound."""
    cfg = load_config(None, ["platoon.followers=4", "mpc.horizon=4", 'platoon.topology="predecessor_leader"'])
    cfg = cfg.replace("sim.duration", 3.0, source="test")
    res = LocalEngine(cfg, record=False).run()
    assert res.ok, res
    sizes = [
        len(p)
        for t, p in res.kept.messages.raw(next(t for t in res.kept.messages if t.endswith("radio/ready")))
    ]
    assert sizes and max(sizes) <= ready_size(cfg) <= 1.6 * max(sizes), (max(sizes), ready_size(cfg))
