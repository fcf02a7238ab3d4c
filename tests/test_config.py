import tomllib

import pytest

from platoon.config import DEFAULT_CONFIG, ConfigError, load_config, parse_override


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
