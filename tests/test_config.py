import json
import math
import re
import tomllib

import pytest

from platoon.config import DEFAULT_CONFIG, ConfigError, config_from_dict, load_config, parse_override


def test_default_config_is_table1():
    cfg = load_config()
    p = cfg.mpc_params()
    assert DEFAULT_CONFIG.name == "paper.toml"
    assert (p.horizon, p.R, p.d_safe, p.eps, p.modes) == (2, (5e-5, 5e-5), 0.15, 0.006, 8)
    assert cfg.leader.profile == "paper"


def test_overrides_by_dotted_name():
    cfg = load_config(overrides=["mpc.horizon=3", "mpc.R=[0, 0]", "leader.profile=curve"])
    assert cfg.mpc.horizon == 3 and cfg.mpc.R == (0.0, 0.0) and cfg.leader.profile == "curve"
    assert parse_override("sim.seed = 4") == ("sim.seed", 4)


@pytest.mark.parametrize(
    "text, match",
    [
        ("[mpc]\nhorizn = 2\n", r"unknown key 'mpc.horizn'"),
        ("[mpcc]\nhorizon = 2\n", r"unknown key 'mpcc.horizon'"),
        ("[mpc]\nhorizon = 'two'\n", r"mpc.horizon: expected an integer"),
        ("[mpc]\nhorizon = 0\n", r"mpc.horizon: expected an integer from 1 to 8"),
        ("[mpc]\nQ = [1, 1]\n", r"mpc.Q: expected a list of 3 numbers"),
        ("[mpc]\nomega_min = 7.0\n", r"omega_min must be below omega_max"),
        ("[mpc]\nprediction = 'psychic'\n", r"mpc.prediction: expected one of"),
        ("[mpc]\nback_off = 'never'\n", r"mpc.back_off: expected one of"),
        ("[mpc]\nown_filter = 0.0\n", r"mpc.own_filter: expected a number in \(0, 1\]"),
        ("[mpc]\nlead_window = -0.1\n", r"mpc.lead_window: expected a number from 0 to 1"),
        ("mpc = 3\n", r"mpc: expected a \[section\] table"),
        ("[mpc\n", r"not valid TOML"),
    ],
)
def test_bad_config_files_name_file_and_key(tmp_path, text, match):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=match) as info:
        load_config(path)
    assert str(path) in str(info.value)


def test_bad_overrides_and_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="expected key=value"):
        load_config(overrides=["mpc.horizon"])
    with pytest.raises(ConfigError, match=r"--set mpc.horizon=x: mpc.horizon: expected an integer"):
        load_config(overrides=["mpc.horizon=x"])
    with pytest.raises(ConfigError, match="cannot read config"):
        load_config(tmp_path / "missing.toml")


def _flat(d, prefix=""):
    for k, v in d.items():
        if isinstance(v, dict):
            yield from _flat(v, prefix + k + ".")
        else:
            yield prefix + k, v


def test_every_shipped_config_loads_with_the_values_it_gives():
    paths = sorted(DEFAULT_CONFIG.parent.glob("*.toml"))
    names = {p.stem for p in paths}
    assert {"paper", "long_chain", "paper_fig6_7", "paper_fig8_9", "paper_fig10_11"} <= names
    for path in paths:
        loaded = dict(_flat(load_config(path).to_dict()))
        given = dict(_flat(tomllib.loads(path.read_text())))
        assert given, path
        for key, value in given.items():
            assert loaded[key] == value, (path.name, key)


def test_the_long_chain_config_is_paper_toml_with_a_longer_chain_and_a_finer_camera():
    base = dict(_flat(load_config().to_dict()))
    long = dict(_flat(load_config(DEFAULT_CONFIG.parent / "long_chain.toml").to_dict()))
    changed = {k: long[k] for k in base if base[k] != long[k]}
    assert changed == {
        "platoon.followers": 20,
        "camera.width_px": 1920,
        "camera.height_px": 1080,
    }


def test_shipped_configs_go_by_name_and_a_sweep_spec_is_not_a_run_config(tmp_path, monkeypatch):
    from platoon.shipped import resolve_config, shipped_configs

    assert resolve_config(None) == DEFAULT_CONFIG and resolve_config("paper") == DEFAULT_CONFIG
    assert resolve_config("long_chain.toml") == shipped_configs()["long_chain"]
    monkeypatch.chdir(tmp_path)
    (tmp_path / "paper").write_text("[mpc]\nhorizon = 1\n")  # a file of that name wins over the shipped one
    assert load_config("paper").mpc.horizon == 1
    spec = tmp_path / "study.toml"
    spec.write_text('[sweep]\nbase = "paper"\n')
    with pytest.raises(ConfigError, match="a sweep spec, not a run config"):
        load_config(spec)
    assert all(p.parent == DEFAULT_CONFIG.parent for p in shipped_configs().values())


def test_time_budget_is_a_number_or_auto():
    assert load_config().mpc.time_budget == "auto" and load_config().time_budget() == 0.0  # lockstep: exact
    rt = load_config(None, ['run.clock="realtime"'])
    assert rt.time_budget() == pytest.approx(0.5 * rt.run.deadline * rt.mpc.Ts)
    assert load_config(None, ["mpc.time_budget=0.004"]).time_budget() == 0.004
    for bad in ('mpc.time_budget="soon"', "mpc.time_budget=-1", "mpc.time_budget=true"):
        with pytest.raises(ConfigError, match="mpc.time_budget"):
            load_config(None, [bad])


def test_per_robot_tables_set_one_robots_values_and_nothing_else(tmp_path):
    """[robots.<name>.<section>] (issue 26): in a file, dotted in --set, short where unambiguous."""
    path = tmp_path / "mixed.toml"
    path.write_text(
        "[platoon]\nfollowers = 3\n[robots.f2.robot]\nr = 0.025\n[robots.f2.mpc]\nhorizon = 1\n"
        "[robots.leader.start]\nx = 0.9\ny = 0.6\ntheta = 0.0\n"
    )
    cfg = load_config(path, ["robots.f3.l=0.06", "robots.f3.mpc.Q=[2.0, 2.0, 0.2]"])
    base = load_config(None, ["platoon.followers=3"])
    f2, f3 = cfg.for_robot("f2"), cfg.for_robot("f3")
    assert (f2.robot.r, f2.mpc.horizon, f2.robot.l) == (0.025, 1, base.robot.l)
    assert (f3.robot.l, f3.mpc.Q, f3.robot.r) == (0.06, (2.0, 2.0, 0.2), base.robot.r)
    assert cfg.for_robot("f1").robot == base.robot and cfg.for_robot("f1").mpc.horizon == base.mpc.horizon
    # The margin is the run's, resolved once for every robot (the same float for each).
    assert {cfg.for_robot(n).mpc.margin for n in ("f1", "f2", "f3")} == {cfg.margin()}
    # Given start poses are kept; the others line up behind the robot ahead.
    poses, _ = cfg.layout()
    assert poses[0].tolist() == [0.9, 0.6, 0.0] and poses[1][0] == pytest.approx(0.9 - cfg.platoon.gap)
    # The recording's config holds them, and reads back to the same config.
    data = cfg.to_dict()
    assert data["robots"] == {
        "f2": {"robot": {"r": 0.025}, "mpc": {"horizon": 1}},
        "f3": {"robot": {"l": 0.06}, "mpc": {"Q": [2.0, 2.0, 0.2]}},
        "leader": {"start": {"x": 0.9, "y": 0.6, "theta": 0.0}},
    }
    from platoon.config import config_from_dict

    assert config_from_dict(data) == cfg
    # A run with none writes no robots key: its config's bytes are as before.
    assert "robots" not in base.to_dict()


@pytest.mark.parametrize(
    ("override", "match"),
    [
        ("robots.f4.robot.r=0.02", r"robots\.f4: no such robot in this run .*leader, f1, f2, f3"),
        ("robots.f1.mpc.d_safe=0.2", r"mpc\.d_safe cannot be set per robot"),
        ("robots.f1.omega_max=3", r"say one of robots\.f1\.robot\.omega_max, robots\.f1\.mpc\.omega_max"),
        ("robots.leader.mpc.horizon=1", r"the leader has no controller"),
        ("robots.x1.robot.r=0.02", r"'x1' is not a robot's name"),
        ("robots.f1.robot.r=-0.02", r"robots\.f1\.robot\.r: expected a positive number"),
        ("robots.f1.mpc.omega_min=9", r"robots\.f1: omega_min must be below omega_max"),
        ("robots.f2.start.x=5.0", r"robots\.f2\.start \(5, 0, 0\) is outside the camera field, 1\.6 x 1\.2"),
        ("robots.f1.start.x=0.12", r"f2, behind the robot ahead, \(-0\.08, 0, 0\) is outside the camera"),
        ("robots.f1.robot=1", r"unknown key .robots\.f1\.robot.; per robot: robot\.\{r,l,omega_max\}"),
    ],
)
def test_bad_per_robot_values_are_one_line(override, match):
    with pytest.raises(ConfigError, match=match) as err:
        load_config(None, ["platoon.followers=3", override])
    assert "\n" not in str(err.value)


def test_a_robots_table_may_come_before_the_followers_that_hold_it(tmp_path):
    """A file's [robots.f5] is checked once its overrides are in: --set may add the follower."""
    path = tmp_path / "five.toml"
    path.write_text("[robots.f5.robot]\nr = 0.025\n")
    assert load_config(path, ["platoon.followers=5"]).for_robot("f5").robot.r == 0.025
    with pytest.raises(ConfigError, match=r"five\.toml: robots\.f5: no such robot"):
        load_config(path)


def test_a_robots_controller_keeps_within_its_own_wheels_unless_told_looser():
    # Issue 36, item 6: robots.f2.robot.omega_max = 4 left f2's MPC at paper.toml's ±2 pi.
    cfg = load_config(None, ["platoon.followers=3", "robots.f2.robot.omega_max=4"])
    f2, f1 = cfg.for_robot("f2"), cfg.for_robot("f1")
    assert (f2.mpc.omega_min, f2.mpc.omega_max) == (-4.0, 4.0)
    assert (f1.mpc.omega_min, f1.mpc.omega_max) == (-2 * math.pi, 2 * math.pi)
    tighter = load_config(
        None, ["platoon.followers=3", "robots.f2.robot.omega_max=4", "robots.f2.mpc.omega_max=3"]
    )
    assert tighter.for_robot("f2").mpc.omega_max == 3.0 and tighter.for_robot("f2").mpc.omega_min == -4.0
    for over, key in (
        (
            ["robots.f2.robot.omega_max=4", "robots.f2.mpc.omega_max=5"],
            "robots.f2.mpc.omega_max: 5 is looser",
        ),
        (
            ["robots.f2.robot.omega_max=4", "robots.f2.mpc.omega_min=-4.5"],
            "robots.f2.mpc.omega_min: -4.5 is looser",
        ),
        (["robot.omega_max=3"], "mpc.omega_max: 6.28319 is looser than robot.omega_max = 3"),
        (["mpc.omega_max=7"], "mpc.omega_max: 7 is looser"),
    ):
        with pytest.raises(ConfigError, match=re.escape(key)):
            load_config(None, ["platoon.followers=3", *over])
    # Unset limits follow the wheels (a config that gives none).
    assert load_config(None, ["robot.omega_max=3", "mpc.omega_max=3", "mpc.omega_min=-3"]).mpc.omega_max == 3
    # A recorded config is taken as it was recorded (older recordings replay with their limits).
    old = load_config(None, ["platoon.followers=3"]).to_dict()
    old["robots"] = {"f2": {"robot": {"omega_max": 4.0}}}
    assert config_from_dict(old).for_robot("f2").mpc.omega_max == 2 * math.pi


@pytest.mark.parametrize("name", ["paper", "mixed", "maneuvers", "obstacles"])
def test_a_resolved_config_written_as_json_reads_back_the_same(tmp_path, name):
    # What the launcher writes for its nodes when handed a config made in code.
    cfg = load_config(name).replace("sim.seed", 7)
    path = tmp_path / "config.json"
    path.write_text(json.dumps(cfg.to_dict()))
    assert load_config(path) == cfg
    assert load_config(path, ["sim.seed=8"]) == cfg.replace("sim.seed", 8)
    path.write_text("{not json")
    with pytest.raises(ConfigError, match="not valid JSON"):
        load_config(path)
    path.write_text("[1, 2]")
    with pytest.raises(ConfigError, match="a JSON object of sections"):
        load_config(path)
