"""The noise fit's search and its bias states: the bias-state noise (names, gradient, fit,
likelihood-ratio tests), the whitened coordinates BFGS runs in and where it stops (a file of
its own beside tests/test_tuning_cli.py, so that the two workers of the Monte-Carlo and
noise-fit lane share the work)."""

from __future__ import annotations

import dataclasses
import math

import jax
import numpy as np
import pytest

from jaxslam import config as config_mod
from jaxslam import logs, pipeline, sim
from tests.test_tuning_cli import START, _log
from tuning import noise as noise_mod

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
