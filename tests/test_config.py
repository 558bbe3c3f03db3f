"""The typed run configuration (jaxslam.config.Config): one name per noise number, the old
short names deprecated, and a lossless JSON round trip (issue 19)."""

import json
import warnings
from pathlib import Path

import jax
import numpy as np
import pytest

from jaxslam import cli
from jaxslam import config as config_mod
from jaxslam.contracts import FilterOptions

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
    assert list(config_mod.DEFAULTS["noise"]) == list(LONG)
    assert dict(zip(SHORT, LONG, strict=True)) == config_mod.DEPRECATED_NOISE_KEYS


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
    assert old.to_dict()["noise"] == LONG  # written with the long names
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
