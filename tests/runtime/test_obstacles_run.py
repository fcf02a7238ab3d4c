"""Obstacles in a real run (issue 26): static bodies the world counts collisions with, in the record."""

import pytest

from agents.local import LocalEngine
from platoon.analysis.metrics import summary
from platoon.analysis.replay import replay
from platoon.config import load_config
from platoon.io.recording import read_recording
from platoon.io.scene import SCENE_TOPIC

pytestmark = pytest.mark.slow

#: configs/obstacles.toml: three obstacles along the paper path, one inside its left turn where
#: followers aiming straight at their predecessor cut the corner; K = 3 on the trail, avoid all.
CONFIG = "obstacles"


def safe_run(tmp_path, config, over, name):
    """A real run of ``config`` with ``over`` that ends well, nothing colliding: (recording, ground truth)."""
    res = LocalEngine(load_config(config, over), record=tmp_path / f"{name}.mcap").run()
    assert res.ok, res.returncodes
    rec = read_recording(res.recording)
    assert not [e for e in rec.topic("world/events") if e.get("kind") == "collision"]
    return rec, summary(rec)["ground_truth"]


def test_a_follower_cutting_the_corner_hits_the_obstacle_and_the_run_says_so(tmp_path):
    """The paper's loop (direct reference, Eq. 13 on the predecessor only) knows no obstacle."""
    over = ["platoon.reference=direct", "mpc.avoid=predecessor"]
    res = LocalEngine(load_config(CONFIG, over), record=tmp_path / "corner.mcap").run()
    assert res.ok, res.returncodes
    rec = read_recording(res.recording)
    hits = [e for e in rec.topic("world/events") if e.get("kind") == "collision"]
    assert hits and all(e["robots"][1].startswith("obstacle") for e in hits), hits
    s = summary(rec)
    gt = s["ground_truth"]
    assert gt["min_obstacle_clearance_m"] < 0 and gt["closest_obstacle"][1] == "obstacle0"
    assert sum(f["collisions"] for f in s["followers"].values()) == len(hits)
    assert gt["min_robot_distance_m"] >= load_config(None).mpc.d_safe  # robots kept apart
    # The recording's config holds the obstacles; its Foxglove scene, recorded live, draws them.
    assert len(rec.config["world"]["obstacles"]) == 3
    scenes = [data for _, data in rec.messages.raw(SCENE_TOPIC)]
    assert scenes and all(b"obstacles" in data for data in scenes[1:])


def test_on_the_trail_the_followers_keep_off_the_corner_and_replay_exactly(tmp_path):
    """configs/obstacles.toml as shipped (trail, avoid all), seed 2 (of 0-9 the closest two robots came)."""
    rec, gt = safe_run(tmp_path, CONFIG, ["sim.seed=2"], "trail")
    assert (
        gt["min_obstacle_clearance_m"] > 0.02 and gt["min_robot_distance_m"] >= load_config(None).mpc.d_safe
    )
    out = replay(rec)
    assert not out.mismatches and all(n > 0 for n in out.compared.values()), out.mismatches[:3]


def test_guarding_against_everything_keeps_even_the_direct_reference_off_the_obstacle(tmp_path):
    """mpc.avoid = "all": Eq. 13's row for every obstacle and robot in reach; replay exact."""
    rec, gt = safe_run(tmp_path, CONFIG, ["platoon.reference=direct"], "all")  # the config's avoid = "all"
    assert (
        gt["min_obstacle_clearance_m"] >= 0 and gt["min_robot_distance_m"] >= load_config(CONFIG).mpc.d_safe
    )
    # f3 guarded against the robots it saw beside its predecessor f2 (their frames recorded)
    seen = [d.get("others", {}) for d in rec.topic("mpc/f3/diagnostics")]
    assert all(set(s) == {"leader", "f1"} for s in seen[5:])
    out = replay(rec)
    assert not out.mismatches and all(n > 0 for n in out.compared.values()), out.mismatches[:3]


def test_a_figure_eight_round_two_circles_on_the_trail_guarding_everything_is_safe(tmp_path):
    """The README's table, last row, seed 0: figure-eight leader, a 0.15 m circle in each lobe."""
    lobes = "world.obstacles=[{x=0.45,y=0.80,radius=0.15},{x=1.15,y=0.80,radius=0.15}]"
    over = ["platoon.reference=trail", "mpc.avoid=all", lobes]
    cfg = load_config("figure_eight", over)
    _, gt = safe_run(tmp_path, "figure_eight", over, "eight")
    assert gt["min_obstacle_clearance_m"] >= 0 and gt["min_robot_distance_m"] >= cfg.mpc.d_safe
    assert max(gt["path_rms_m"].values()) < 0.08  # on the leader's path, within Eq. 13's chord
