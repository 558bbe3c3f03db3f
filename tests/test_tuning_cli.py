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


def test_checkpointed_reverse_gradient_equals_forward_mode_through_run_filter():
    """The fit's gradient (reverse mode over checkpointed, zero-padded segments) against an
    independent path: forward mode (one jvp per parameter) through the plain ``run_filter``
    scan, and the value against run_filter's summed log-likelihood."""
    cfg = config_mod.merge(START)
    prep = noise_mod.prepare([_log(4, 50.0), _log(5, 37.0)], cfg)
    params = config_mod.filter_params(cfg)._replace(nav_gate_prob=jax.numpy.asarray(1.0))
    labels = noise_mod.canonical(noise_mod.associate(prep, cfg, params.noise))
    inputs = noise_mod.labelled_inputs(prep, labels)
    pose0, std0 = jax.numpy.asarray(prep.pose0), jax.numpy.asarray(prep.std0)
    n_max = noise_mod.labelled_slots(labels)
    assert inputs.dt.shape[1] % noise_mod.CHUNK != 0  # the padding is exercised
    theta = jax.numpy.asarray(noise_mod.theta_of(params.noise)) + 0.1

    def plain(th):
        p = params._replace(noise=noise_mod.noise_of(th, params.noise))
        out = noise_mod._filter_logs(p, inputs, pose0, std0, n_max, noise_mod.KNOWN)
        return -jax.numpy.sum(out.loglik)

    value, grad = noise_mod._value_and_grad(theta, params, inputs, pose0, std0, n_max)
    assert float(value) == pytest.approx(float(plain(theta)), rel=1e-12)
    basis = np.eye(theta.shape[0])
    forward = np.array([float(jax.jvp(plain, (theta,), (jax.numpy.asarray(e),))[1]) for e in basis])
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


BIAS_MODEL = {"compass_bias": True, "dvl_scale": True, "gyro_bias": True}


def _biased_log(seed: int, duration: float, walk_deg: float) -> logs.MissionLog:
    """A realistic navigation-only mission (compass bias walk ``walk_deg`` deg/sqrt(s), DVL
    scale, gyro bias) with a position fix every 5 s: the fixes make the compass bias
    observable."""
    sc = sim.SimConfig(
        max_duration=duration,
        realistic=True,
        compass_bias_walk_deg=walk_deg,
        fix_interval=5.0,
    )
    log = pipeline.mission_to_log(
        sim.simulate_jit(jax.random.key(seed), "one_loop", sc), "one_loop", seed, sc
    )
    return dataclasses.replace(log, sonar={k: v[:0] for k, v in log.sonar.items()})


def test_fit_noise_names_follow_the_model():
    assert noise_mod.names_for(None) == noise_mod.NAMES
    assert noise_mod.names_for(config_mod.merge({}).options().model) == noise_mod.NAMES
    model = config_mod.merge({"model": {"compass_bias": True, "dvl_scale": True}}).options().model
    assert noise_mod.names_for(model) == (
        *noise_mod.NAMES,
        "compass_bias_walk",
        "compass_bias_std",
        "dvl_scale_walk",
        "dvl_scale_std",
    )


def test_bias_noise_gradient_matches_central_differences():
    """The reverse-mode gradient of the fit's negative log-likelihood w.r.t. the log bias
    noise (walks and initial stds) against central finite differences of the value."""
    cfg = config_mod.merge({**START, "model": BIAS_MODEL, "filter": {"n_max": 8}})
    prep = noise_mod.prepare([_biased_log(6, 60.0, 0.2)], cfg)
    params = config_mod.filter_params(cfg)
    known = noise_mod.known_options(cfg)
    names = noise_mod.names_for(known.model)
    assert len(names) == len(noise_mod.NAMES) + 6
    labels = np.full(np.shape(prep.inputs.sonar_valid), -1)
    args = (
        params,
        noise_mod.labelled_inputs(prep, labels),
        jax.numpy.asarray(prep.pose0),
        jax.numpy.asarray(prep.std0),
    )
    theta = jax.numpy.asarray(noise_mod.theta_of(params.noise, names))
    _, grad = noise_mod._value_and_grad(theta, *args, 8, known)
    h = 1e-5
    for j in range(len(noise_mod.NAMES), len(names)):
        e = np.zeros(len(names))
        e[j] = h
        plus = float(noise_mod._nll(theta + e, *args, 8, known))
        minus = float(noise_mod._nll(theta - e, *args, 8, known))
        fd = (plus - minus) / (2 * h)
        assert float(grad[j]) == pytest.approx(fd, rel=1e-5, abs=1e-6), names[j]
    assert np.count_nonzero(np.asarray(grad)[len(noise_mod.NAMES) :]) >= 5


def test_fit_noise_moves_the_compass_bias_walk_toward_the_truth():
    """A known compass bias walk (0.2 deg/sqrt(s)); the fit starts a factor 5 below it and ends
    closer to the truth; with the model off the fit has only the seven paper parameters. A
    noise that starts at exactly 0 (the DVL scale's walk: the simulated scale is constant) is
    held at 0 while the others are fitted (its log is -inf: the search must not see it)."""
    true_walk = math.radians(0.2)
    log = _biased_log(7, 200.0, 0.2)
    start = {
        "noise": {**START["noise"], "compass_bias_walk": true_walk / 5, "dvl_scale_walk": 0.0},
        "model": BIAS_MODEL,
        "filter": {"n_max": 8},
    }
    fit = noise_mod.fit_noise([log], config_mod.merge(start), max_rounds=1, max_steps=60)
    assert set(fit.estimate) == set(noise_mod.names_for(config_mod.merge(start).options().model))
    assert abs(math.log(fit.estimate["compass_bias_walk"] / true_walk)) < math.log(5) / 2
    assert fit.negloglik < fit.start_negloglik
    assert fit.estimate["dvl_scale_walk"] == 0.0 and float(fit.noise.dvl_scale_walk) == 0.0
    assert not fit.identifiable["dvl_scale_walk"] and fit.std_error["dvl_scale_walk"] is None
    assert fit.bfgs[-1]["result"] != "nonfinite"
    others = [v for k, v in fit.estimate.items() if k != "dvl_scale_walk"]
    assert all(math.isfinite(v) and v > 0 for v in others)


def test_bias_state_tests_are_nested_likelihood_ratios():
    """The likelihood-ratio tests of the bias states. The likelihood without a state equals
    the likelihood with it at zero initial std and zero walk (nested models, to rounding);
    ``lr`` is twice their difference from the full model's, its threshold and p-value those of
    scipy's chi-square. A log whose compass reads 3 degrees off (fixes every 5 s) supports the
    compass bias by far; the same mission without any bias does not, at a prior expecting one."""
    from scipy import stats

    model = {"compass_bias": True, "dvl_scale": True}
    noise = {"range_std": 1.0, "bearing_std": math.radians(2.0), "dvl_std": 0.04}
    noise |= {"compass_std": math.radians(1.0), "compass_bias_std": 0.05}
    cfg = config_mod.merge({"noise": noise, "model": model, "filter": {"n_max": 8}})
    biased = _biased_log(4, 120.0, 0.0)
    heading = dataclasses.replace(
        biased, compass={**biased.compass, "heading": biased.compass["heading"] + 0.05}
    )
    fitted = config_mod.filter_params(cfg).noise
    tests = noise_mod.bias_state_tests([heading], cfg, fitted)
    assert set(tests) == {"compass_bias", "dvl_scale"}
    for state, t in tests.items():
        assert t["threshold"] == pytest.approx(stats.chi2.ppf(0.95, t["dof"]), rel=1e-6), state
        assert t["p_value"] == pytest.approx(stats.chi2.sf(max(t["lr"], 0), t["dof"]), abs=1e-9)
        assert t["supported"] == (t["lr"] > t["threshold"])
    assert tests["compass_bias"]["dof"] == 2 and tests["compass_bias"]["lr"] > 100
    assert tests["compass_bias"]["supported"]

    # nested: the state at zero noise is the model without it
    prep = noise_mod.prepare([heading], cfg)
    labels = np.full(np.shape(prep.inputs.sonar_valid), -1)
    zero = fitted._replace(compass_bias_std=fitted.compass_bias_std * 0.0)
    zero = zero._replace(compass_bias_walk=zero.compass_bias_walk * 0.0)
    off = cfg.updated({"model": {"compass_bias": False}})
    at_zero = noise_mod._model_nll(prep, labels, cfg, zero)
    without = noise_mod._model_nll(prep, labels, off, fitted)
    assert at_zero == pytest.approx(without, rel=1e-10, abs=1e-8)
    full = noise_mod._model_nll(prep, labels, cfg, fitted)
    assert tests["compass_bias"]["lr"] == pytest.approx(2 * (without - full), rel=1e-9)

    unbiased = _log(4, 120.0, sonar=False)  # nominal sensors: no bias at all
    unbiased = dataclasses.replace(unbiased, fixes=biased.fixes)
    quiet = noise_mod.bias_state_tests([unbiased], cfg, fitted)
    assert not quiet["compass_bias"]["supported"], quiet


def test_whitening_makes_the_free_block_of_the_hessian_the_identity():
    rng = np.random.default_rng(7)
    a = rng.normal(size=(5, 5))
    hess = a @ a.T + 0.1 * np.eye(5)
    hess[1, 2] = hess[2, 1] = 3.0  # not positive definite any more
    free = np.array([True, True, True, False, True])
    w = noise_mod.whitening(hess, free)
    idx = np.flatnonzero(free)
    sub = hess[np.ix_(idx, idx)]
    lam, vec = np.linalg.eigh(sub)
    assert lam.min() < 0  # the case the absolute eigenvalues are for
    modulus = vec @ np.diag(np.abs(lam)) @ vec.T  # the positive definite |H|
    ws = w[np.ix_(idx, idx)]
    np.testing.assert_allclose(ws.T @ modulus @ ws, np.eye(idx.size), atol=1e-12)
    np.testing.assert_array_equal(w[3], np.eye(5)[3])  # held coordinates stay put
    np.testing.assert_array_equal(w[:, 3], np.eye(5)[:, 3])
    # a flat direction is scaled at most by 1/sqrt(floor * largest eigenvalue)
    flat = noise_mod.whitening(np.diag([4.0, 0.0]), np.array([True, True]), floor=1e-6)
    # (W W' is the inverse of the floored |H|, whatever the order of the eigenvectors)
    np.testing.assert_allclose(flat @ flat.T, np.diag([0.25, 1 / 4e-6]), rtol=1e-12)
    np.testing.assert_array_equal(noise_mod.whitening(hess, np.zeros(5, bool)), np.eye(5))


def test_rewhitening_makes_the_learnt_hessian_the_identity_in_the_new_coordinates():
    """The next round's whitening turns the Hessian BFGS learnt in this round's coordinates y
    (u = u0 + W y) into the identity: W' with W'^T H_u W' = I, H_u that Hessian in u."""
    rng = np.random.default_rng(3)
    free = np.array([True, False, True, True])
    idx = np.flatnonzero(free)
    w = np.eye(4)
    w[np.ix_(idx, idx)] = rng.normal(size=(3, 3)) + 3 * np.eye(3)
    a = rng.normal(size=(4, 4))
    h_y = a @ a.T + 0.2 * np.eye(4)  # the held coordinate's row is not used
    w_sub = w[np.ix_(idx, idx)]
    w_inv = np.linalg.solve(w_sub, np.eye(3))
    h_u = w_inv.T @ h_y[np.ix_(idx, idx)] @ w_inv  # y = W^-1 (u - u0)
    new = noise_mod.rewhitening(w, h_y, free)
    ns = new[np.ix_(idx, idx)]
    np.testing.assert_allclose(ns.T @ h_u @ ns, np.eye(3), atol=1e-10)
    np.testing.assert_array_equal(new[1], np.eye(4)[1])
    np.testing.assert_array_equal(new[:, 1], np.eye(4)[:, 1])
    # a non-finite Hessian (a failed round) keeps the whitening it had
    np.testing.assert_array_equal(noise_mod.rewhitening(w, np.full((4, 4), np.nan), free), w)


def test_fit_noise_stops_where_the_gradient_is_zero_to_its_standard_errors():
    """The preconditioned BFGS stops at a stationary point: at the fit the Newton decrement
    g' H^-1 g (central-difference Hessian of the exact gradient, the squared distance to the
    optimum in standard errors) is below 1e-4, from a start every sigma a factor of 2 off."""
    cfg = config_mod.merge(START)
    log = _log(5, 40.0)
    fit = noise_mod.fit_noise([log], cfg, max_rounds=1)
    assert fit.bfgs[0]["converged"], fit.bfgs
    prep = noise_mod.prepare([log], cfg)
    params = config_mod.filter_params(cfg)
    labels = noise_mod.canonical(noise_mod.associate(prep, cfg, params.noise))  # round 1's
    args = (
        params,
        noise_mod.labelled_inputs(prep, labels),
        jax.numpy.asarray(prep.pose0),
        jax.numpy.asarray(prep.std0),
    )
    slots = noise_mod.labelled_slots(labels)
    theta = jax.numpy.asarray(noise_mod.theta_of(fit.noise))
    free = np.array([fit.identifiable[n] for n in noise_mod.NAMES])
    _, grad = noise_mod._value_and_grad(theta, *args, slots)
    hess = noise_mod._fd_hessian(theta, args, slots, free)
    g = np.asarray(grad)[free]
    decrement = float(g @ np.linalg.solve(hess[np.ix_(free, free)], g))
    assert 0 <= decrement < 1e-4, (decrement, g)
    # and the decrement at the start is large: the test can tell a fit from no fit
    _, grad0 = noise_mod._value_and_grad(
        jax.numpy.asarray(noise_mod.theta_of(params.noise)), *args, slots
    )
    g0 = np.asarray(grad0)[free]
    assert float(g0 @ np.linalg.solve(hess[np.ix_(free, free)], g0)) > 100
