"""A heterogeneous platoon (issue 26): every robot on its own wheels, limits and controller."""

import math

import numpy as np
import pytest

from agents.local import LocalEngine
from platoon.analysis.replay import replay
from platoon.config import load_config
from platoon.io.recording import read_recording
from platoon.problem.chain import robot_names
from platoon.problem.model import exact_step
from platoon.sim.world import clip_command

pytestmark = pytest.mark.slow


def test_a_mixed_platoon_drives_each_robot_on_its_own_wheels_and_replays_exactly(tmp_path):
    """configs/mixed.toml, with slip on f2: ground truth, limits and replay per robot."""
    over = ["sim.duration=6.0", "robots.f2.world.slip=0.1"]
    cfg = load_config("mixed", over)
    res = LocalEngine(cfg, record=tmp_path / "mixed.mcap").run()
    assert res.ok, res.returncodes
    rec = read_recording(res.recording)
    # The recording's config holds every robot's own values.
    assert rec.config["robots"]["f2"]["robot"]["r"] == 0.025
    assert rec.config["robots"]["f4"]["mpc"]["horizon"] == 1
    dt = cfg.mpc.Ts / cfg.world.substeps
    for name in robot_names(cfg.platoon.followers):
        mine = cfg.for_robot(name)
        r_true = mine.robot.r * (1.0 + mine.world.radius_error) * (1.0 - mine.world.slip)
        cmds = {m["tick"]: (m["omega_l"], m["omega_r"]) for m in rec.topic(f"cmd/{name}")}
        poses = rec.topic(f"world/{name}/pose")
        assert len(poses) == 4 * len(cmds) + 1
        worst = 0.0
        for i, (a, b) in enumerate(zip(poses, poses[1:])):
            wheels = clip_command(cmds[i // cfg.world.substeps], mine.robot.omega_max)
            q = np.array([a["x"], a["y"], a["theta"]])
            want = exact_step(q, np.array(wheels), dt, r_true, mine.robot.l)
            got = np.array([b["x"], b["y"], b["theta"]])
            worst = max(worst, float(np.abs(want - got).max()))
            # Its speed over the substep: r_robot (1 - slip) / 2 (omega_L + omega_R).
            v = r_true * (wheels[0] + wheels[1]) / 2
            w = r_true * (wheels[1] - wheels[0]) / mine.robot.l
            chord = 2 * v / w * math.sin(w * dt / 2) if abs(w) > 1e-12 else v * dt
            assert math.hypot(b["x"] - a["x"], b["y"] - a["y"]) == pytest.approx(abs(chord), abs=1e-12)
        assert worst <= 1e-12, (name, worst)
        if name != "leader":  # its commands within its own controller's limits
            sent = np.array(list(cmds.values()))
            assert sent.min() >= mine.mpc.omega_min - 1e-9 and sent.max() <= mine.mpc.omega_max + 1e-9, name
    f2 = np.array([[m["omega_l"], m["omega_r"]] for m in rec.topic("cmd/f2")])
    f1 = np.array([[m["omega_l"], m["omega_r"]] for m in rec.topic("cmd/f1")])
    # Its own limit binds: f2 never turns a wheel faster than 5 rad/s, f1 does.
    assert np.abs(f2).max() <= 5.0 + 1e-9 < np.abs(f1).max()
    out = replay(rec)
    assert not out.mismatches and all(out.compared[f] > 0 for f in robot_names(5)[1:]), out.mismatches[:3]
