"""Leader paths: the shipped figure eight and lane change, waypoints (inline and CSV), a user's own."""

from __future__ import annotations

import json
import math
import sys
import textwrap

import numpy as np
import pytest

from platoon.config import ConfigError, load_config
from platoon.control.leaders import leader_path, leader_record, read_waypoints
from platoon.problem.leader import PROFILES
from platoon.problem.model import exact_step


def drive(path, cfg, T):
    """The leader's poses under ``path`` for ``T`` seconds (Eq. 4, nominal wheels)."""
    p = cfg.mpc_params()
    pose = np.array([cfg.leader.x, cfg.leader.y, cfg.leader.theta])
    out = [pose]
    for k in range(int(round(T / p.Ts))):
        pose = exact_step(pose, np.array(path.wheels(k * p.Ts, p.r, p.l)), p.Ts, p.r, p.l)
        out.append(pose)
    return np.array(out)


def eight_csv(path, cfg, step=1.0):
    """A figure eight as waypoints (t, x, y), drawn from the leader's start, one lap."""
    R, v = 0.35, 0.08
    x0, y0 = cfg.leader.x, cfg.leader.y
    rows = ["t,x,y"]
    for t in np.arange(0.0, 57.0, step):
        a = max(0.0, t - 1.0) * v / R
        if a <= 2 * math.pi:
            x, y = x0 - R + R * math.cos(a), y0 + R * math.sin(a)
        else:
            b = min(a - 2 * math.pi, 2 * math.pi)
            x, y = x0 + R - R * math.cos(b), y0 + R * math.sin(b)
        rows.append(f"{t:g},{x:.6f},{y:.6f}")
    path.write_text("\n".join(rows) + "\n")
    return path


@pytest.mark.slow
def test_the_figure_eight_has_lobes_followers_can_trail_and_fits_a_k3_field(run_local):
    cfg = load_config("figure_eight", [])
    prof = PROFILES["figure_eight"]
    p = cfg.mpc_params()
    v, w = prof.speeds(5.0)
    assert v / w >= 2 * p.desired_distance((0.0, 0.0))  # lobe radius >= 2 d_des
    events = dict((name, t) for t, name in prof.events)
    assert events["decel_start"] - events["lap_start"] <= 60.0
    poses = drive(prof, cfg, events["decel_start"])
    lap = poses[int(round(events["lap_start"] / p.Ts))]
    assert np.hypot(*(poses[-1, :2] - lap[:2])) < 0.01  # one lap: back where it began
    res, summary = run_local(cfg)
    w_field, h_field = cfg.layout()[1]
    rr = cfg.world.robot_radius
    assert (w_field, h_field) == (cfg.camera.field_w, cfg.camera.field_h)  # the default field
    xy = np.array(
        [(m["x"], m["y"]) for n in res.kept.robots("cmd") for m in res.kept.topic(f"world/{n}/pose")]
    )
    assert xy[:, 0].min() >= rr and xy[:, 0].max() <= w_field - rr
    assert xy[:, 1].min() >= rr and xy[:, 1].max() <= h_field - rr
    assert min(m["min_gap_m"] for m in summary["followers"].values()) >= p.d_safe


def test_the_lane_change_shifts_a_lane_and_goes_on_straight():
    cfg = load_config(None, ['leader.profile="lane_change"'])
    prof = leader_path(cfg)
    th0 = cfg.leader.theta
    poses = drive(prof, cfg, prof.duration)
    side = -math.sin(th0) * (poses[:, 0] - poses[0, 0]) + math.cos(th0) * (poses[:, 1] - poses[0, 1])
    assert 0.15 < side[-1] < 0.22 and abs(poses[-1, 2] - th0) < 1e-9
    names = [n for _, n in prof.events]
    assert names == ["lane_change_start", "lane_change_end", "decel_start"]


def test_waypoints_from_csv_are_passed_at_their_times_within_the_wheel_limits(tmp_path):
    base = load_config("figure_eight", [])
    csv = eight_csv(tmp_path / "eight.csv", base)
    cfg = load_config("figure_eight", ['leader.profile="waypoints"', f'leader.path="{csv}"'])
    path = leader_path(cfg)
    wp = read_waypoints(csv)
    poses = drive(path, cfg, wp[-1, 0])
    idx = np.round(wp[:, 0] / cfg.mpc.Ts).astype(int)
    err = np.hypot(poses[idx, 0] - wp[:, 1], poses[idx, 1] - wp[:, 2])
    assert err.max() < 0.02, err.max()
    assert max(max(abs(a), abs(b)) for a, b in path.commands) <= cfg.robot.omega_max + 1e-12
    assert path.events == ((wp[-1, 0], "path_end"),)
    inline = load_config("figure_eight", ['leader.profile="waypoints"', f"leader.waypoints={wp.tolist()}"])
    assert leader_path(inline).commands == path.commands
    record = leader_record(cfg)
    assert record["profile"] == "waypoints" and json.loads(record["events"]) == [
        {"t": wp[-1, 0], "name": "path_end"}
    ]


@pytest.mark.parametrize(
    "text, says",
    [
        (None, "no such file"),
        ("time,x,y\n0,1,1\n1,2,2\n", "no column t"),
        ("t,x\n0,1\n1,2\n", "no column y"),
        ("t,x,y\n0,1,1\n2,2,2\n1,3,3\n", "time goes backwards at row 3"),
        ("t,x,y\n0,1,1\n0,2,2\n", "time goes backwards at row 2"),
        ("t,x,y\n0,1,1\n1,a,2\n", "must be a number"),
        ("t,x,y\n0,1,1\n", "at least 2 waypoints"),
    ],
)
def test_a_bad_waypoint_file_is_one_line(tmp_path, text, says):
    path = tmp_path / "wp.csv"
    if text is not None:
        path.write_text(text)
    cfg = load_config(None, ['leader.profile="waypoints"', f'leader.path="{path}"'])
    with pytest.raises(ConfigError, match=says) as info:
        leader_path(cfg)
    assert "\n" not in str(info.value)


def test_a_users_leader_function_is_a_leader_path(tmp_path, monkeypatch):
    (tmp_path / "userlead.py").write_text(
        textwrap.dedent(
            """
            from platoon.problem.leader import Profile, Segment

            def slalom(cfg):
                return Profile("slalom", (Segment(1.0, 0.05), Segment(2.0, 0.05, 0.3)), decel_start=2.5)

            def broken(cfg):
                return 42
            """
        )
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    cfg = load_config(None, ['leader.profile="userlead:slalom"'])
    assert leader_path(cfg).wheels(2.0, 0.02, 0.05)[1] > leader_path(cfg).wheels(2.0, 0.02, 0.05)[0]
    assert json.loads(leader_record(cfg)["events"]) == [{"t": 2.5, "name": "decel_start"}]
    with pytest.raises(ConfigError, match="its path has no wheels, duration, events"):
        leader_path(load_config(None, ['leader.profile="userlead:broken"']))
    with pytest.raises(ConfigError, match="has no nothing"):
        leader_path(load_config(None, ['leader.profile="userlead:nothing"']))
    # An installed package registers it by name (entry point group platoon.leaders).
    dist = tmp_path / "userlead-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: userlead\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text("[platoon.leaders]\nslalom = userlead:slalom\n")
    named = load_config(None, ['leader.profile="slalom"'])  # a registered name passes the config
    assert leader_path(named).events == ((2.5, "decel_start"),)
    sys.modules.pop("userlead", None)
