"""The typed run configuration (jaxslam.config.Config): one name per noise number, the old
short names deprecated, and a lossless JSON round trip (issue 19)."""

import json
import warnings
from pathlib import Path

import jax
import numpy as np
import pytest

from jaxslam import cli, defaults, ekf
from jaxslam import config as config_mod
from jaxslam.contracts import FilterOptions, NavModel

CONFIGS = Path(__file__).resolve().parents[1] / "experiments" / "configs"

# a value for every noise setting, none of them the default
LONG = {
    "position_process_std": [0.02, 0.03],
    "heading_process_std": 0.004,
    "velocity_process_std": [0.006, 0.007],
    "range_std": 0.7,
    "bearing_std": 0.03,
    "compass_std": 0.02,
    "dvl_std": [0.04, 0.05],
}
SHORT = {
    "q_xy": [0.02, 0.03],
    "q_phi": 0.004,
    "q_v": [0.006, 0.007],
    "r_range": 0.7,
    "r_bearing": 0.03,
    "r_heading": 0.02,
    "r_vel": [0.04, 0.05],
}


def _leaves(params):
    return [np.asarray(x) for x in jax.tree.leaves(params)]


def test_the_long_noise_names_are_canonical_and_the_short_ones_their_aliases():
    # the seven of the paper's model, then the bias states' (one name each: the filter's), then
    # the sonar measurement model
    assert list(config_mod.DEFAULTS["noise"]) == [
        *LONG,
        *defaults.BIAS_NOISE,
        *defaults.SONAR,
        *defaults.MOTION,
    ]
    assert dict(zip(SHORT, LONG, strict=True)) == config_mod.DEPRECATED_NOISE_KEYS


def test_the_sonar_model_reaches_the_options_and_the_params():
    cfg = config_mod.merge({"noise": {"sonar_model": "student_t", "sonar_dof": 2.5}})
    assert cfg.options().sonar_model == "student_t"
    assert float(cfg.filter_params().noise.sonar_dof) == 2.5
    assert config_mod.merge({}).options().sonar_model == "gaussian"
    exclusive = config_mod.merge({"association": {"exclusive_returns": True}})
    assert (
        exclusive.options().exclusive_returns
        and not config_mod.merge({}).options().exclusive_returns
    )
    for bad, word in (
        ({"sonar_model": "cauchy"}, "sonar_model"),
        ({"sonar_dof": 0.1}, "sonar_dof"),
    ):
        with pytest.raises(config_mod.ConfigError, match=word):
            config_mod.merge({"noise": bad}, "c.json")


def test_the_heading_noise_from_turns_reaches_the_params_and_may_be_zero():
    assert float(config_mod.merge({}).filter_params().noise.heading_turn_std) == 0.0
    cfg = config_mod.merge({"noise": {"heading_turn_std": 0.15}})
    assert float(cfg.filter_params().noise.heading_turn_std) == 0.15
    assert (
        float(config_mod.merge({"noise": {"heading_turn_std": 0}}).filter_params().noise[-1]) == 0
    )
    for bad in (-0.1, 1e4):
        with pytest.raises(config_mod.ConfigError, match="heading_turn_std"):
            config_mod.merge({"noise": {"heading_turn_std": bad}}, "c.json")


@pytest.mark.parametrize("short", list(SHORT))
def test_a_deprecated_noise_key_warns_naming_the_new_one_and_gives_the_same_params(short):
    long = config_mod.DEPRECATED_NOISE_KEYS[short]
    with pytest.warns(config_mod.DeprecatedKeyWarning) as record:
        old = config_mod.merge({"noise": {short: SHORT[short]}}, "c.json")
    messages = [str(w.message) for w in record]
    assert len(messages) == 1 and "\n" not in messages[0], messages
    assert f"'noise.{short}'" in messages[0] and f"'noise.{long}'" in messages[0]
    assert "c.json" in messages[0] and "deprecated" in messages[0]
    assert issubclass(config_mod.DeprecatedKeyWarning, DeprecationWarning)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the long name: no warning
        new = config_mod.merge({"noise": {long: LONG[long]}})
    assert old == new
    assert old != config_mod.merge({})  # the value reached the config
    for a, b in zip(_leaves(old.filter_params()), _leaves(new.filter_params()), strict=True):
        np.testing.assert_array_equal(a, b)


def test_all_short_keys_at_once_equal_all_long_keys():
    with pytest.warns(config_mod.DeprecatedKeyWarning) as record:
        old = config_mod.merge({"noise": SHORT})
    assert len(record) == len(SHORT)
    new = config_mod.merge({"noise": LONG})
    assert old == new
    # long names
    assert old.to_dict()["noise"] == {
        **LONG,
        **defaults.BIAS_NOISE,
        **defaults.SONAR,
        **defaults.MOTION,
    }
    params = new.filter_params()
    for long, short in config_mod.NOISE_ALIASES.items():
        np.testing.assert_array_equal(np.asarray(getattr(params.noise, short)), LONG[long])


def test_a_bad_deprecated_key_is_one_error_naming_it_and_no_warning():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(config_mod.ConfigError, match=r"'noise\.r_range' must be positive"):
            config_mod.merge({"noise": {"r_range": -1}})


def test_the_command_line_prints_the_deprecation_on_one_line(tmp_path, capsys):
    cfg = tmp_path / "old.json"
    cfg.write_text(json.dumps({"noise": {"r_heading": 0.02}}))
    blocked = tmp_path / "a_file"
    blocked.write_text("not a log folder")  # the command stops after loading the config
    rc = cli.main(["simulate", "--out", str(blocked), "--config", str(cfg)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 2, err
    assert err[0].startswith("jaxslam: warning: ") and "'noise.compass_std'" in err[0], err
    assert "'noise.r_heading' is deprecated" in err[0]
    assert err[1].startswith("jaxslam: error: ")


@pytest.mark.parametrize(
    "user",
    [
        {},
        {"noise": LONG, "association": {"method": "jcbb", "gate_prob": 0.95, "max_nodes": 7}},
        {
            "detector": {"anchor": "first", "buffer": 3, "tol": 5.0},
            "filter": {"n_max": 12, "m_max": 3, "dt": 0.2, "dtype": "float32"},
            "sim": {"clutter_rate": 0.5, "realistic": True, "max_duration": 100.0},
        },
        {
            "model": {"compass_bias": True, "gyro_bias": True},
            "noise": {"compass_bias_walk": 0.0, "dvl_misalignment_std": 0.01},
            "sim": {"gyro_bias_deg_s": 0.1, "fix_interval": 30.0, "fix_until": 600.0},
        },
    ],
)
def test_config_round_trip_load_dump_load_is_equal(tmp_path, user):
    path = tmp_path / "c.json"
    path.write_text(json.dumps(user))
    cfg = config_mod.load(path)
    again = tmp_path / "again.json"
    again.write_text(cfg.dumps())
    assert config_mod.load(again) == cfg
    assert hash(config_mod.load(again)) == hash(cfg)  # frozen and hashable
    assert json.loads(cfg.dumps()) == cfg.to_dict()
    assert set(cfg.to_dict()) == set(config_mod.DEFAULTS)
    for section, values in user.items():  # every setting given is kept
        for key, value in values.items():
            assert cfg.to_dict()[section][key] == value, (section, key)


@pytest.mark.parametrize("path", sorted(CONFIGS.glob("*.json")), ids=lambda p: p.name)
def test_shipped_configs_use_the_long_names_and_round_trip(path, tmp_path):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no deprecated key left in a shipped config
        cfg = config_mod.load(path)
    again = tmp_path / "again.json"
    again.write_text(cfg.dumps())
    assert config_mod.load(again) == cfg


def test_options_and_params_come_from_the_typed_config():
    cfg = config_mod.merge(
        {
            "association": {"method": "nn", "max_nodes": 9, "nav_gate_streak": 2},
            "detector": {"anchor": "first", "buffer": 4},
            "filter": {"jacobians": "fej"},
        }
    )
    assert cfg.options() == FilterOptions(
        association="nn", jacobians="fej", max_nodes=9, nav_gate_streak=2, anchor="first", buffer=4
    )
    assert cfg.options(loop_gate=True).loop_gate is True
    assert cfg.static_settings() == {"max_nodes": 9, "nav_gate_streak": 2}
    assert cfg.updated({"filter": {"n_max": 5}}).filter.n_max == 5
    with pytest.raises(config_mod.ConfigError, match="filter.n_max"):
        cfg.updated({"filter": {"n_max": 0}})


# a value for every bias-state noise setting, none of them the default
BIAS = {
    "gyro_bias_std": 0.002,
    "gyro_bias_walk": 3e-5,
    "compass_bias_std": 0.05,
    "compass_bias_walk": 2e-4,
    "dvl_scale_std": 0.01,
    "dvl_scale_walk": 2e-6,
    "dvl_misalignment_std": 0.02,
}


def test_the_model_section_is_off_by_default_and_sets_the_filter_options():
    cfg = config_mod.merge({})
    assert cfg.to_dict()["model"] == defaults.MODEL
    assert not any(defaults.MODEL.values())
    assert cfg.options().model == NavModel() and cfg.options().model.n_bias == 0
    assert cfg.options() == FilterOptions()  # the paper's model: the default options
    for name in defaults.MODEL:
        on = config_mod.merge({"model": {name: True}}).options().model
        assert on.biases == (name,), name
    every = config_mod.merge({"model": dict.fromkeys(defaults.MODEL, True)}).options().model
    assert every.biases == ("gyro_bias", "compass_bias", "dvl_scale", "dvl_misalignment")
    assert every.nav_dim == 9


def test_the_bias_noise_reaches_the_filter_params_by_its_one_name():
    params = config_mod.merge({"noise": BIAS}).filter_params("float64")
    for name, value in BIAS.items():
        assert float(getattr(params.noise, name)) == value, name
    # the defaults are the library's (jaxslam.defaults.BIAS_NOISE, ekf.default_noise)
    default = config_mod.merge({}).filter_params("float64").noise
    library = ekf.default_noise(np.float64)
    for name, value in defaults.BIAS_NOISE.items():
        assert float(getattr(default, name)) == value == float(getattr(library, name)), name


def test_a_bias_random_walk_may_be_zero_its_initial_std_may_not():
    cfg = config_mod.merge({"noise": dict.fromkeys(config_mod._WALKS, 0)})
    for name in ("gyro_bias_walk", "compass_bias_walk", "dvl_scale_walk"):
        assert getattr(cfg.noise, name) == 0.0


@pytest.mark.parametrize(
    ("user", "message"),
    [
        ({"model": {"compass_bias": 1}}, "'model.compass_bias' must be true or false, got 1"),
        ({"model": {"dvl_scale": "yes"}}, "'model.dvl_scale' must be true or false"),
        ({"model": {"gyro": True}}, "unknown key 'model.gyro' (known: compass_bias, dvl_scale"),
        ({"model": [True]}, "section 'model' must be an object"),
        ({"noise": {"gyro_bias_walk": -1e-4}}, "'noise.gyro_bias_walk' must be 0 or positive"),
        ({"noise": {"compass_bias_std": 0}}, "'noise.compass_bias_std' must be positive"),
        ({"noise": {"dvl_scale_std": 1e4}}, "'noise.dvl_scale_std' must lie in [1e-09, 1000]"),
        ({"noise": {"dvl_scale_walk": 1e-12}}, "'noise.dvl_scale_walk' must lie in [1e-09"),
        ({"noise": {"dvl_misalignment_std": [0.1]}}, "'noise.dvl_misalignment_std' must be a"),
        ({"noise": {"gyro_bias": 0.1}}, "unknown key 'noise.gyro_bias' (known: "),
    ],
)
def test_bad_model_and_bias_noise_settings_are_one_line_errors(user, message):
    with pytest.raises(config_mod.ConfigError) as e:
        config_mod.merge(user, "c.json")
    text = str(e.value)
    assert message in text and text.startswith("c.json: ") and "\n" not in text, text


def test_fit_noise_standard_errors_may_name_the_bias_noise():
    cfg = config_mod.merge({"noise": {"standard_errors": {"compass_bias_walk": 1e-5}}})
    assert cfg == config_mod.merge({})
