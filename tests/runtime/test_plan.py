"""The launcher's steps one at a time: plan (which process runs which nodes) and finish, no run."""

import subprocess
import sys
from pathlib import Path

from platoon.config import load_config
from platoon.io.graph import run_graph
from platoon.io.messages import Keys
from platoon.runtime.launcher import finish, plan
from platoon.runtime.paths import RunPaths
from platoon.runtime.supervisor import LaunchResult


def test_plan_groups_controllers_skips_external_nodes_and_starts_the_world_last():
    cfg = load_config(None, ["platoon.followers=5", "run.controllers_per_process=2"])
    paths = RunPaths.of("p", folder=Path("/somewhere"))
    graph = run_graph(cfg, Keys("p"))
    units = plan(graph, cfg, ["--run", "p"], paths, "127.0.0.1:0", ("controller-f3", "leader"))
    assert [u.label for u in units] == [
        "recorder",
        "camera",
        "viewer",
        "controllers-f1-f2",
        "controllers-f4-f5",
        "world",
    ]
    by = {u.label: u for u in units}
    assert by["controllers-f1-f2"].names == ("controller-f1", "controller-f2")
    assert by["controllers-f4-f5"].args[-2:] == ("--robot", "f4,f5")
    assert by["controllers-f4-f5"].robots == ("f4", "f5")
    assert by["recorder"].args[-2:] == ("--record", "/somewhere/p.mcap")
    assert by["viewer"].args[-2:] == ("--foxglove", "127.0.0.1:0")
    assert all(u.args[1:3] == ("--run", "p") for u in units)


def test_finish_ends_what_is_left_and_a_node_ended_after_done_has_hung():
    done_early = subprocess.Popen([sys.executable, "-c", "pass"])
    done_early.wait()
    stuck = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    result = LaunchResult("f", Path("f.mcap"), done={"reason": "duration"})
    try:
        finish(result, {"camera": done_early, "leader": stuck}, grace=0.2, router=None)
    finally:
        if stuck.poll() is None:
            stuck.kill()
            stuck.wait()
    assert result.returncodes["camera"] == 0 and result.returncodes["leader"] != 0
    assert result.hung == ["leader"] and result.failed == ["leader"]
