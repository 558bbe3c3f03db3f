"""Issue 18 items 8, 11, 12, 20 and 25: option defaults in --help, fit-noise convergence,
full-map returns, config comments, memory limits, and numeric options with ranges."""

from __future__ import annotations

import argparse
import json

import jax
import numpy as np
import pytest

from jaxslam import cli, logs, pipeline, sim
from tests.test_cli import OUTPUTS


def _subparsers(parser: argparse.ArgumentParser, prefix=()):
    """(command words, parser) of every sub-command, nested ones (convert mrclam) included."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield (*prefix, name), sub
                yield from _subparsers(sub, (*prefix, name))


def _tiny_log(path, seconds: float, seed: int = 0):
    """A simulated one_loop log cut to its first ``seconds`` (a few steps: fast tests)."""
    sc = sim.SimConfig(max_duration=seconds)
    log = pipeline.mission_to_log(
        sim.simulate_jit(jax.random.key(seed), "one_loop", sc), "one_loop", seed, sc
    )
    logs.write_log(path, log)
    return path


# issue 18 item 8
def test_every_subcommands_help_shows_each_options_default():
    parser = cli.build_parser()
    commands = dict(_subparsers(parser))
    assert {("tune",), ("fit-noise",), ("run",), ("montecarlo",), ("simulate",)} <= set(commands)
    checked = 0
    for words, sub in commands.items():
        sub.format_help()  # every help renders
        for action in sub._actions:
            if action.default in (None, argparse.SUPPRESS) or action.nargs == 0:
                continue  # no default to show (flags are off unless given)
            fmt = sub._get_formatter()
            fmt.add_argument(action)
            entry = " ".join(fmt.format_help().split())
            assert f"(default: {action.default})" in entry, (words, action.dest, entry)
            checked += 1
    assert checked >= 20  # tune and montecarlo alone have more options with defaults


# issue 18 item 8
def test_fit_noise_reports_that_it_stopped_at_max_steps(tmp_path, capsys):
    log = _tiny_log(tmp_path / "log", 6.0)
    start = tmp_path / "start.json"
    start.write_text(json.dumps({"noise": {"r_range": 1.0}, "filter": {"n_max": 16}}))
    out = tmp_path / "noise.json"
    argv = ["fit-noise", str(log), "--out", str(out), "--config", str(start)]
    assert cli.main([*argv, "--max-rounds", "1", "--max-steps", "1"]) == 0
    report = json.loads((tmp_path / "noise.report.json").read_text())
    bfgs = report["bfgs"]
    assert bfgs["converged"] is False
    assert bfgs["steps"] == 1 and bfgs["max_steps"] == 1
    assert bfgs["result"].endswith("max_steps_reached") and "max_steps" in bfgs["message"]
    assert len(bfgs["rounds"]) == report["association_rounds"] == 1
    err = capsys.readouterr().err
    assert "warning: BFGS did not converge" in err and "--max-steps" in err


# issue 18 item 8
def test_fit_noise_max_steps_is_an_option_with_a_range(capsys):
    assert cli.main(["fit-noise", "LOG", "--out", "n.json", "--max-steps", "0"]) == 2
    assert "argument --max-steps: 0 is outside" in capsys.readouterr().err


BAD_NUMBERS = [
    (["simulate", "--out", "L", "--seed", "99999999999999999999999"], "--seed"),
    (["simulate", "--out", "L", "--seed", "-1"], "[0, 2147483647]"),
    (["montecarlo", "--out", "M", "--memory-gb", "nan"], "not a finite number"),
    (["montecarlo", "--out", "M", "--memory-gb", "inf"], "not a finite number"),
    (["montecarlo", "--out", "M", "--memory-gb", "0"], "--memory-gb"),
    (["montecarlo", "--out", "M", "--seed", "99999999999"], "[0, 2147483647]"),
    (["montecarlo", "--out", "M", "--missions", "0"], "--missions"),
    (["montecarlo", "--out", "M", "--chunk", "x"], "not an integer"),
    (["tune", "--scenario", "one_loop", "--out", "T.json", "--beta", "nan"], "--beta"),
    (["tune", "--scenario", "one_loop", "--out", "T.json", "--min-precision", "2"], "[0, 1]"),
    (["tune", "--scenario", "one_loop", "--out", "T.json", "--n-max", "0"], "--n-max"),
    (["tune", "--scenario", "one_loop", "--out", "T.json", "--n-max", "16385"], "16384"),
    (["tune", "--scenario", "one_loop", "--out", "T.json", "--clutter", "-1"], "--clutter"),
    (["tune", "--scenario", "one_loop", "--out", "T.json", "--seed", "2147483648"], "--seed"),
    (["fit-noise", "L", "--out", "N.json", "--max-rounds", "1e9"], "not an integer"),
    (["convert", "mrclam", "D", "--robot", "0", "--out", "L"], "--robot"),
    (["convert", "stpere", "D", "--out", "L", "--dvl-yaw", "inf"], "--dvl-yaw"),
]


# issue 18 item 25
@pytest.mark.parametrize(
    ("argv", "fragment"), BAD_NUMBERS, ids=[" ".join(a) for a, _ in BAD_NUMBERS]
)
def test_bad_numeric_options_are_one_line_argparse_errors(argv, fragment, capsys):
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err  # one line, no usage block, no traceback
    assert err[0].startswith(f"jaxslam {argv[0]}") and ": error: argument" in err[0], err
    assert fragment in err[0] and err[0].endswith("--help)"), err


# issue 18 item 25
def test_seed_range_ends_where_jax_keys_and_int32_still_hold_it():
    from jaxslam.argtypes import MAX_SEED, SEED

    assert SEED(str(MAX_SEED)) == MAX_SEED
    # jax keeps the seed exactly (no wrap-around), and montecarlo's int32 holds it
    assert np.int32(MAX_SEED) == MAX_SEED
    data = np.asarray(jax.random.key_data(jax.random.key(MAX_SEED)))
    assert int(data[-1]) == MAX_SEED
    with pytest.raises(argparse.ArgumentTypeError):
        SEED(str(MAX_SEED + 1))


# issue 18 item 12
def test_config_comments_are_accepted_and_ignored_at_every_level(tmp_path):
    from jaxslam import config as config_mod

    plain = {
        "noise": {"r_range": 0.7, "compass_std": 0.02},
        "association": {"gate_prob": 0.95},
        "detector": {"dt2": 100.0},
        "filter": {"n_max": 32},
        "sim": {"clutter_rate": 0.2},
    }
    commented = {
        "comment": "tuned for the marina logs",
        **{
            section: {"comment": {"why": f"the {section} section", "by": ["me"]}, **values}
            for section, values in plain.items()
        },
    }
    commented["noise"]["comment"] = "a string comment"
    path = tmp_path / "c.json"
    path.write_text(json.dumps(commented))
    assert config_mod.load(path) == config_mod.merge(plain)
    assert config_mod.merge({"comment": {"a": 1}}) == config_mod.merge({})
    with pytest.raises(config_mod.ConfigError, match="'filter.comment' must be a string or"):
        config_mod.merge({"filter": {"comment": 3}})


# issue 18 item 12
def test_unknown_noise_key_error_lists_the_long_names_too():
    from jaxslam import config as config_mod

    with pytest.raises(config_mod.ConfigError) as e:
        config_mod.merge({"noise": {"compas_std": 0.01}})
    message = str(e.value)
    assert "'noise.compas_std'" in message
    for long, short in config_mod.NOISE_ALIASES.items():
        assert long in message and short in message, long
    assert "comment" in message and "\n" not in message
    with pytest.raises(config_mod.ConfigError, match="comment"):
        config_mod.merge({"filtr": {}})


# issue 18 item 11
def test_returns_lost_to_a_full_map_are_map_full_and_exit_3(tmp_path, capsys):
    log = _tiny_log(tmp_path / "log", 60.0)  # 3 landmarks seen
    config = tmp_path / "small.json"
    config.write_text(json.dumps({"filter": {"n_max": 2}, "association": {"method": "known"}}))
    rc = cli.main(["run", str(log), "--out", str(tmp_path / "out"), "--config", str(config)])
    err = capsys.readouterr().err
    assert rc == 3, err
    assert cli.EXIT_MAP_FULL == 3
    (folder,) = (tmp_path / "out").iterdir()
    for name in OUTPUTS:
        assert (folder / name).stat().st_size > 0, name
    report = json.loads((folder / "report.json").read_text())
    rows = [r.split(",") for r in (folder / "associations.csv").read_text().splitlines()[1:]]
    status = [r[5] for r in rows]
    lost = report["counts"]["landmark_overflow"]
    assert lost > 0 and status.count("map_full") == lost
    assert status.count("new") == report["counts"]["new"] <= 2 + report["counts"]["removed"]
    # the surplus of a step (m_max) keeps its own word; none here
    assert status.count("overflow") == report["counts"]["return_overflow"] == 0
    assert "jaxslam: warning: " in err and f"{lost} sonar returns were LOST" in err
    assert "n_max = 2" in err and "exit status 3" in err


def _must_not_run(*args, **kwargs):
    raise AssertionError("compiled and ran a filter that cannot fit")


# issue 18 item 20
def test_a_capacity_that_cannot_fit_is_refused_before_compiling(tmp_path, capsys, monkeypatch):
    from jaxslam import memory, montecarlo, pipeline

    monkeypatch.setattr(memory, "available_bytes", lambda: 16 * 10**9)  # a 16 GB machine
    monkeypatch.setattr(pipeline, "run_logs", _must_not_run)
    monkeypatch.setattr(montecarlo, "run_montecarlo", _must_not_run)
    log = _tiny_log(tmp_path / "log", 6.0)
    config = tmp_path / "huge.json"
    config.write_text(json.dumps({"filter": {"n_max": 16384}}))
    # the covariance alone: (5 + 2 * 16384)^2 float64 entries = 8.6 GB, plus the scan's copies
    assert memory.filter_bytes(16384, 8) >= 8 * (5 + 2 * 16384) ** 2
    for argv in (
        ["run", str(log), "--out", str(tmp_path / "out")],
        ["montecarlo", "--missions", "1", "--out", str(tmp_path / "mc")],
    ):
        assert cli.main([*argv, "--config", str(config)]) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("jaxslam: error: "), err
        assert "n_max = 16384" in err[0] and "GB" in err[0] and "16 GB" in err[0], err[0]
    assert not list((tmp_path / "out").rglob("report.json"))  # no result written
    assert not (tmp_path / "mc" / "summary.json").exists()


# issue 18 item 20
def test_xla_out_of_memory_is_one_line(tmp_path, capsys, monkeypatch):
    from jaxslam import pipeline

    def exhausted(*args, **kwargs):
        raise jax.errors.JaxRuntimeError(
            "RESOURCE_EXHAUSTED: Out of memory while trying to allocate 68719476736 bytes.\n"
            "BufferAssignment OOM Debugging.\nBufferAssignment stats: ..."
        )

    monkeypatch.setattr(pipeline, "run_logs", exhausted)
    log = _tiny_log(tmp_path / "log", 6.0)
    assert cli.main(["run", str(log), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("jaxslam: error: out of memory"), err
    assert "68719476736 bytes" in err[0] and "n_max" in err[0]
    assert not list((tmp_path / "out").rglob("report.json"))  # no result written

    def other(*args, **kwargs):  # any other runtime error is a bug: not hidden
        raise jax.errors.JaxRuntimeError("INTERNAL: something else")

    monkeypatch.setattr(pipeline, "run_logs", other)
    with pytest.raises(jax.errors.JaxRuntimeError):
        cli.main(["run", str(log), "--out", str(tmp_path / "out")])
