"""``jaxslam tune`` and ``jaxslam fit-noise`` end to end (the commands come from the tuning
package through the ``jaxslam.commands`` entry point), and the noise fit on simulated logs
whose noise is known."""

from __future__ import annotations

import dataclasses
import json
import math

import jax
import numpy as np
import pytest

from jaxslam import cli, logs, pipeline, sim
from jaxslam import config as config_mod
from tuning import noise as noise_mod

TRUE_MEASUREMENT = {  # the simulator's nominal sensors (jaxslam.sim.SimConfig)
    "range_std": 0.5,
    "bearing_std": math.radians(1.0),
    "compass_std": math.radians(1.0),
    "dvl_std": 0.02,
}
START = {  # every measurement sigma wrong by a factor of 2
    "noise": {
        "r_range": 1.0,
        "r_bearing": math.radians(2.0),
        "r_heading": math.radians(0.5),
        "r_vel": [0.04, 0.04],
    },
    "filter": {"n_max": 32},
}


def test_tune_writes_a_config_run_accepts_and_a_report(tmp_path):
    cfg = tmp_path / "start.json"
    cfg.write_text(json.dumps({"association": {"method": "nn"}}))
    out = tmp_path / "tuned.json"
    argv = [
        "tune",
        "--scenario",
        "one_loop",
        "--missions",
        "2",
        "--candidates",
        "48",
        "--n-max",
        "64",
        "--config",
        str(cfg),
        "--out",
        str(out),
    ]
    assert cli.main(argv) == 0
    tuned = config_mod.load(out)  # loads as a run config
    report = json.loads((tmp_path / "tuned.report.json").read_text())
    for k, v in report["tuned"].items():
        assert getattr(tuned.detector, k) == pytest.approx(v)
    assert tuned.association.method == "nn"  # the rest of the start config is kept
    assert report["train"]["tuned"]["objective"] >= report["train"]["default"]["objective"]
    assert set(report["test"]) == {"default", "tuned"}
    assert report["missions"]["test_seed"] != report["missions"]["train_seed"]
    assert report["evaluations"] == len(report["history"]["score"]) >= 48
    assert (tmp_path / "tuned.png").stat().st_size > 0
    assert not (tmp_path / "tuned.json.work").exists()  # work removed once finished


def test_tune_refuses_resume_with_other_settings_and_bad_options(tmp_path, capsys):
    out = tmp_path / "t.json"
    work = tmp_path / "t.json.work"
    work.mkdir()
    (work / "fingerprint.json").write_text(json.dumps({"fingerprint": "something else"}))
    argv = ["tune", "--scenario", "one_loop", "--missions", "2", "--out", str(out), "--resume"]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "other settings" in err[0]
    assert cli.main(["tune", "--scenario", "one_loop", "--missions", "0", "--out", str(out)]) == 2
    assert "argument --missions: 0 is outside [1, " in capsys.readouterr().err  # issue 18 item 25
    assert cli.main(["tune", "--scenario", "one_loop", "--out", str(tmp_path)]) == 2
    assert not out.exists()


def _log(seed: int, duration: float, sonar: bool = True) -> logs.MissionLog:
    sc = sim.SimConfig(max_duration=duration)
    log = pipeline.mission_to_log(
        sim.simulate_jit(jax.random.key(seed), "one_loop", sc), "one_loop", seed, sc
    )
    if not sonar:
        log = dataclasses.replace(log, sonar={k: v[:0] for k, v in log.sonar.items()})
    return log


def test_fit_noise_recovers_measurement_noise_within_its_standard_errors(tmp_path, capsys):
    dirs = []
    for seed in (1,):
        d = tmp_path / f"log{seed}"
        logs.write_log(d, _log(seed, 60.0))
        dirs.append(str(d))
    start = tmp_path / "start.json"
    start.write_text(json.dumps(START))
    out = tmp_path / "noise.json"
    argv = ["fit-noise", *dirs, "--out", str(out), "--config", str(start), "--max-rounds", "2"]
    assert cli.main(argv) == 0
    written = json.loads(out.read_text())
    cfg = config_mod.load(out)  # `run --config` accepts it
    report = json.loads((tmp_path / "noise.report.json").read_text())
    for name, truth in TRUE_MEASUREMENT.items():
        est, se = report["estimate"][name], report["std_error"][name]
        assert se is not None and 0 < se < 0.2 * truth, (name, est, se)
        assert abs(est - truth) <= 4 * se, (name, est, truth, se)  # a 4-sigma bound
        assert written["noise"][name] == pytest.approx(est)
        assert written["noise"]["standard_errors"][name] == pytest.approx(se)
    assert cfg.noise.range_std == pytest.approx(report["estimate"]["range_std"])
    assert list(cfg.noise.dvl_std) == pytest.approx([report["estimate"]["dvl_std"]] * 2)
    assert report["negloglik"]["fitted"] < report["negloglik"]["start"]
    assert report["nis"]["navigation"]["inside"] and report["nis"]["sonar"]["inside"]


def test_fit_noise_on_a_navigation_only_log_holds_sonar_noise(tmp_path):
    cfg = config_mod.merge(START)
    phases = []
    fit = noise_mod.fit_noise(
        [_log(3, 60.0, sonar=False)],
        cfg,
        max_rounds=1,
        phase=lambda text, done: phases.append((text, done)),
    )
    # what runs next, announced before each blocking stage (a ticker prints it meanwhile),
    # with the stages done so far: association, the BFGS round, then the standard errors
    assert [d for _, d in phases] == sorted(d for _, d in phases)
    assert phases[0] == ("association (labels from the starting noise)", 0)
    assert any(t.startswith("round 1: BFGS") and d == 0 for t, d in phases)
    assert phases[-1] == ("standard errors (finite-difference Hessian)", 1)
    for name in ("range_std", "bearing_std", "position_process_std"):
        assert not fit.identifiable[name] and fit.std_error[name] is None
        start = math.exp(
            noise_mod.theta_of(config_mod.filter_params(cfg).noise)[noise_mod.NAMES.index(name)]
        )
        assert fit.estimate[name] == pytest.approx(start)
    for name in ("compass_std", "dvl_std"):
        truth, se = TRUE_MEASUREMENT[name], fit.std_error[name]
        assert fit.identifiable[name] and abs(fit.estimate[name] - truth) <= 4 * se
    assert fit.nis["sonar"]["dof"] == 0


def test_fit_noise_stops_a_sigma_the_likelihood_drives_to_zero_at_its_floor():
    # a noiseless compass (the true heading): the likelihood rises without bound as its sigma
    # goes to zero; the fit must stop at the floor, say so, and still fit the DVL
    log = _log(3, 60.0, sonar=False)
    gt = log.groundtruth
    exact = np.interp(log.compass["t"], gt["t"], np.unwrap(gt["heading"]))
    log = dataclasses.replace(log, compass={"t": log.compass["t"], "heading": exact})
    cfg = config_mod.merge(START)
    fit = noise_mod.fit_noise([log], cfg, max_rounds=1)
    start = math.radians(0.5)
    floor = start / noise_mod.FLOOR_RATIO
    assert fit.at_floor["compass_std"] and not fit.identifiable["compass_std"]
    assert floor <= fit.estimate["compass_std"] <= 2 * floor
    assert fit.std_error["compass_std"] is None
    assert not fit.at_floor["dvl_std"]
    truth, se = TRUE_MEASUREMENT["dvl_std"], fit.std_error["dvl_std"]
    assert se is not None and abs(fit.estimate["dvl_std"] - truth) <= 4 * se


def test_noise_fit_likelihood_does_not_depend_on_the_slots_it_runs_with():
    # the fit runs its known-association passes with one slot per label (labelled_slots), far
    # fewer than the configured capacity; the likelihood must be the same
    cfg = config_mod.merge({**START, "filter": {"n_max": 96}})
    prep = noise_mod.prepare([_log(2, 40.0)], cfg)
    params = config_mod.filter_params(cfg)
    labels = noise_mod.canonical(noise_mod.associate(prep, cfg, params.noise))
    n_labels = int(labels.max()) + 1
    slots = noise_mod.labelled_slots(labels)
    assert n_labels <= slots < n_labels + 8 and slots % 8 == 0 and slots < 96
    theta = jax.numpy.asarray(noise_mod.theta_of(params.noise))
    args = (
        params,
        noise_mod.labelled_inputs(prep, labels),
        jax.numpy.asarray(prep.pose0),
        jax.numpy.asarray(prep.std0),
    )
    small = float(noise_mod._nll(theta, *args, slots))
    full = float(noise_mod._nll(theta, *args, 96))
    assert small == pytest.approx(full, rel=1e-12)
    assert noise_mod.labelled_slots(np.full((1, 3, 2), -1)) == 8


@pytest.fixture(scope="module")
def two_logs():
    """Two labelled logs of unequal length and the independent reference the fit's passes
    are checked against: the value of the plain ``run_filter`` scan at the full labelled
    capacity, and its gradient by forward mode (one jvp per parameter), at ``theta``."""
    cfg = config_mod.merge(START)
    prep = noise_mod.prepare([_log(4, 50.0), _log(5, 37.0)], cfg)
    params = config_mod.filter_params(cfg)._replace(nav_gate_prob=jax.numpy.asarray(1.0))
    labels = noise_mod.canonical(noise_mod.associate(prep, cfg, params.noise))
    inputs = noise_mod.labelled_inputs(prep, labels)
    pose0, std0 = jax.numpy.asarray(prep.pose0), jax.numpy.asarray(prep.std0)
    n_max = noise_mod.labelled_slots(labels)
    theta = jax.numpy.asarray(noise_mod.theta_of(params.noise)) + 0.1

    def plain(th):
        p = params._replace(noise=noise_mod.noise_of(th, params.noise))
        out = noise_mod._filter_logs(p, inputs, pose0, std0, n_max, noise_mod.KNOWN)
        return -jax.numpy.sum(out.loglik)

    basis = np.eye(theta.shape[0])
    forward = np.array([float(jax.jvp(plain, (theta,), (jax.numpy.asarray(e),))[1]) for e in basis])
    return dict(
        labels=labels,
        args=(params, inputs, pose0, std0),
        n_max=n_max,
        theta=theta,
        value=float(plain(theta)),
        forward=forward,
    )


def test_slot_plan_holds_the_map_and_gives_the_likelihood_and_gradient_at_full_capacity(
    two_logs,
):
    """The fit's passes at capacity rungs along the mission (slot_plan: the belief padded
    between pieces) against the plain run_filter scan at the full labelled capacity: the
    same value, and the reverse-mode gradient equals forward mode through the plain scan;
    every piece holds every label seen by its end (brute force over the steps, two logs)."""
    labels = two_logs["labels"]
    steps = labels.shape[1]
    plan = noise_mod.slot_plan(labels, first_rung=1, block=8)
    assert len(plan) >= 3 and plan[-1][0] == steps
    start = 0
    for stop, slots in plan:
        assert stop > start and (stop % 8 == 0 or stop == steps)
        for t in range(start, stop):
            seen = [np.unique(lab[: t + 1][lab[: t + 1] >= 0]).size for lab in labels]
            assert max(seen) <= slots, (t, seen, slots)
        start = stop
    assert [s for _, s in plan] == sorted(s for _, s in plan)
    assert plan[0][1] < noise_mod.labelled_slots(labels)
    # the default plan of a short log: one piece (the map stays under the first rung, 64)
    assert noise_mod.slot_plan(labels) == ((steps, noise_mod.labelled_slots(labels)),)
    theta, args = two_logs["theta"], two_logs["args"]
    value, grad = noise_mod._value_and_grad(theta, *args, plan)
    assert float(value) == pytest.approx(two_logs["value"], rel=1e-12)
    np.testing.assert_allclose(np.asarray(grad), two_logs["forward"], rtol=1e-8, atol=1e-8)
    with pytest.raises(ValueError, match="slot plan ends"):
        noise_mod._value_and_grad(theta, *args, ((steps - 1, two_logs["n_max"]),))


def test_checkpointed_reverse_gradient_equals_forward_mode_through_run_filter(two_logs):
    """The fit's gradient (reverse mode over checkpointed, zero-padded segments) against an
    independent path: forward mode (one jvp per parameter) through the plain ``run_filter``
    scan, and the value against run_filter's summed log-likelihood."""
    theta, args = two_logs["theta"], two_logs["args"]
    assert args[1].dt.shape[1] % noise_mod.CHUNK != 0  # the padding is exercised
    value, grad = noise_mod._value_and_grad(theta, *args, two_logs["n_max"])
    assert float(value) == pytest.approx(two_logs["value"], rel=1e-12)
    forward = two_logs["forward"]
    np.testing.assert_allclose(np.asarray(grad), forward, rtol=1e-8, atol=1e-8)
    assert np.count_nonzero(forward) >= 5


def test_config_accepts_fit_noise_names_once():
    cfg = config_mod.merge(
        {"noise": {"dvl_std": 0.03, "compass_std": 0.01, "standard_errors": {"dvl_std": 0.001}}}
    )
    assert cfg.noise.dvl_std == (0.03, 0.03) and cfg.noise.compass_std == 0.01
    with pytest.raises(config_mod.ConfigError, match="second time"):
        config_mod.merge({"noise": {"dvl_std": 0.03, "r_vel": [0.02, 0.02]}})
    with pytest.raises(config_mod.ConfigError, match="standard_errors"):
        config_mod.merge({"noise": {"standard_errors": {"dvl_std": -1}}})


def test_chi2_interval_matches_simulation():
    rng = np.random.default_rng(0)
    for dof in (40, 400, 4000):
        lo, hi = noise_mod.chi2_interval(dof)
        x = rng.chisquare(dof, 200000)
        assert np.mean(x < lo) == pytest.approx(0.025, abs=0.003)
        assert np.mean(x > hi) == pytest.approx(0.025, abs=0.003)


def test_jaxslam_never_imports_tuning_and_gets_its_commands_by_entry_point():
    import subprocess
    import sys

    code = (
        "import jaxslam.cli; p = jaxslam.cli.build_parser(); "
        "print(sorted(p._subparsers._group_actions[0].choices))"
    )
    # the parser is built with the plugins loaded; importing jaxslam alone must not pull tuning
    plain = subprocess.run(
        [
            sys.executable,
            "-c",
            "import sys, jaxslam, jaxslam.cli; "
            "print(any(m.startswith('tuning') for m in sys.modules))",
        ],
        capture_output=True,
        text=True,
        check=True,
    )
    assert plain.stdout.strip() == "False"
    full = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    names = full.stdout.splitlines()[0]
    assert "'tune'" in names and "'fit-noise'" in names
