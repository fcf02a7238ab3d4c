"""One platoon, two engines: the same nodes as processes over Zenoh or all in one process, the same bytes.

Every shipped config runs on both engines at seed 0 for a few seconds of sim; their recordings
are compared channel by channel (:func:`platoon.analysis.identity.differences`: everything but
machine time).  The one-process engine's bus checks every put against the run's node graph, and
every key the graph declares is put by one of the runs here.
"""

from __future__ import annotations

from collections import defaultdict

import pytest

from agents.local import LocalEngine
from platoon.analysis.identity import differences, in_log_order, run_channels
from platoon.analysis.metrics import read_summary, summary
from platoon.config import load_config
from platoon.io.graph import run_graph
from platoon.io.messages import Keys
from platoon.io.recording import read_recording
from platoon.io.transport import key_matches
from platoon.runtime import local
from platoon.runtime.launcher import launch
from platoon.runtime.paths import RunPaths
from platoon.shipped import shipped_configs

pytestmark = pytest.mark.slow

SHIPPED = sorted(shipped_configs())
NOTHING = "engines_nothing:Nothing"
#: Beside the shipped configs: a radio that hears the leader too, lossy; and a run stopped by a
#: node's failure (its stop, brake and events keys).
EXTRA = {
    "radio": ("paper", ["platoon.followers=3", "platoon.topology=predecessor_leader", "radio.loss=0.3"]),
    "brake": ("paper", ["platoon.followers=2", 'run.on_failure="brake"', f"controller.kind={NOTHING}"]),
}


@pytest.mark.parametrize("name", SHIPPED)
def test_every_shipped_config_records_the_same_bytes_on_both_engines(tmp_path, name):
    seconds = 2.2 if name == "long_chain" else 3.3  # twenty followers: fewer ticks
    over = [f"sim.duration={seconds}", "sim.seed=0"]
    cfg = load_config(name, over)
    if name == "paper":
        # A config made in code, not what a file and overrides load: the processes engine's nodes
        # run it too (written whole for them), as the local engine does.
        cfg = load_config(name).replace("sim.duration", seconds).replace("sim.seed", 0)
        res = launch(cfg, None, [], record=tmp_path / "p.mcap", summarize=True)
        assert (RunPaths(tmp_path / "p.mcap").logs / "config.json").exists()
        assert read_recording(tmp_path / "p.mcap").config == cfg.to_dict()
    else:
        res = launch(cfg, shipped_configs()[name], over, record=tmp_path / "p.mcap", summarize=True)
    assert res.ok, (res.done, res.failed, res.returncodes)
    mine = LocalEngine(cfg, record=tmp_path / "l.mcap").run()
    assert mine.ok, (mine.done, mine.failed, mine.returncodes)
    a, b = read_recording(tmp_path / "p.mcap"), read_recording(tmp_path / "l.mcap")
    assert not differences(a, b), differences(a, b)[:3]
    # Across channels too: read by log time (Foxglove's way, mcap's), the same messages in the
    # same order, though the processes' messages of a tick came in whatever order they came.
    x, y = in_log_order(tmp_path / "p.mcap"), in_log_order(tmp_path / "l.mcap")
    first = next((i for i, (p, q) in enumerate(zip(x, y)) if p != q), None)
    assert len(x) == len(y) and first is None, (len(x), len(y), first is not None and (x[first], y[first]))
    # Not empty, and not trivially so: every robot's command of every tick is there.
    ticks = round(seconds / cfg.mpc.Ts)
    for robot in a.robots("cmd"):
        assert len(run_channels(b)[f"cmd/{robot}"]) == ticks
    # What the run held in memory is what its file reads back; so is the summary the processes
    # engine's recorder wrote from what it held (the command's table).
    assert run_channels(mine.kept) == run_channels(b)
    held = read_summary(RunPaths(tmp_path / "p.mcap").summary)
    assert held is not None and repr(held) == repr(summary(a))


def _puts(cfg) -> dict[str, set[str]]:
    """Run ``cfg`` on the local engine; every key each node put (the bus checks each against the graph)."""
    seen: dict[str, set[str]] = defaultdict(set)
    engine = LocalEngine(cfg, record=False)
    real = local.LocalRouter.put

    def put(router, key, payload, by):
        seen[by].add(key)
        real(router, key, payload, by)

    local.LocalRouter.put = put  # type: ignore[method-assign]
    try:
        engine.run()
    finally:
        local.LocalRouter.put = real  # type: ignore[method-assign]
    return seen


def test_every_declared_key_is_put_by_a_run_and_no_other(monkeypatch, tmp_path):
    """Each node puts only what the graph declares (the bus raises otherwise), and all of it."""
    (tmp_path / "engines_nothing.py").write_text(
        "class Nothing:\n"
        "    def __init__(self, cfg, robot, rng): self.robot = robot\n"
        "    def decide(self, obs):\n"
        "        if obs.tick == 5 and self.robot == 'f2': raise RuntimeError('a bug')\n"
        "        from platoon.control.protocol import Decision\n"
        "        return Decision((0.0, 0.0), 0.17)\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    runs = {n: (n, []) for n in SHIPPED} | EXTRA
    declared: dict[str, set[str]] = defaultdict(set)
    put: dict[str, set[str]] = defaultdict(set)
    for config, over in runs.values():
        cfg = load_config(config, [*over, "sim.duration=1.1"])
        graph = run_graph(cfg, Keys("x"))
        for node in graph.nodes:
            if node.name != "viewer":
                declared[node.kind].update(p.split("/", 2)[2] for p in node.puts)
        for by, keys in _puts(cfg).items():
            kind = graph.node(by).kind if by != "launcher" else "launcher"
            put[kind].update(k.split("/", 2)[2] for k in keys)
    for kind, keys in declared.items():
        never = {d for d in keys if not any(key_matches(d, k) for k in put[kind])}
        assert not never, f"{kind} declares keys no run puts: {sorted(never)}"
    assert {"control/brake", "world/done"} <= put["launcher"] | put["world"]
