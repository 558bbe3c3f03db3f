"""Issue 18, items 2, 19 and 30: the library's parameters and entry points.

Item 2: the traced parameters are a pytree of floats (``jax.grad`` with respect to them works, as
the README says); item 19: the config refuses probabilities that round to 0 or 1 in the filter's
dtype; item 30: ``init_belief`` and ``run_filter`` cast and check their arguments, with messages
that name the argument."""

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxslam
from jaxslam import config as config_mod
from jaxslam import ekf as F
from jaxslam import sim
from tests import missions

N_MAX = 8


@pytest.fixture(scope="module")
def small():
    """A hand-made 60-step mission (3 sonar slots), its inputs and a float64 belief."""
    ms = missions.random_mission(seed=3, steps=60, m=3, clutter=0.1)
    inputs = missions.to_inputs(ms)
    b0 = F.init_belief(ms["x0"], np.sqrt(np.diag(ms["P0"])), N_MAX, dtype=jnp.float64)
    return ms, inputs, b0


def _scan(params, b0, inputs, association="known"):
    """The definition run_filter implements: a plain scan of the step kernel."""
    return jax.lax.scan(partial(F.step, params, association=association), b0, inputs)


def _assert_trees_equal(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


# ---------------------------------------------------------------------------------------------
# item 2


# issue 18 item 2
@pytest.mark.parametrize("dtype", [None, jnp.float32, jnp.float64])
def test_item2_every_leaf_of_the_params_is_floating(dtype):
    trees = [jaxslam.default_params(dtype), config_mod.merge({}).filter_params(dtype)]
    for tree in trees:
        leaves = jax.tree.leaves(tree)
        # 7 noise arrays, 7 bias-state noise levels (issue 20), the Student-t dof (issue 23),
        # the heading noise from turns, 2 gates, tentative window, nav gate
        assert len(leaves) == 20
        for leaf in leaves:
            assert jnp.issubdtype(jnp.asarray(leaf).dtype, jnp.floating), leaf
    # the integer settings are static settings of the config instead
    cfg = config_mod.merge({"association": {"max_nodes": 7, "nav_gate_streak": 2}})
    assert config_mod.static_settings(cfg) == {"max_nodes": 7, "nav_gate_streak": 2}


# issue 18 item 2
def test_item2_readme_grad_of_loglik_through_run_filter_matches_finite_difference():
    """README "Ten lines of Python": jax.grad with respect to params of out.loglik.sum()
    composes with run_filter; checked against a central difference of the same function."""
    mission = sim.simulate_jit(jax.random.key(0), "one_loop", sim.SimConfig(max_duration=30.0))
    belief0 = jaxslam.init_belief(mission.initial_pose, [0.1, 0.1, 0.02, 0.05, 0.05], n_max=32)
    inputs = mission.inputs

    def loglik(p):
        return jaxslam.run_filter(p, belief0, inputs, association="known")[1].loglik.sum()

    params = jaxslam.default_params()
    grad = jax.grad(loglik)(params)
    assert all(np.all(np.isfinite(g)) for g in jax.tree.leaves(grad))
    for name in ("r_range", "r_heading"):
        sigma = float(getattr(params.noise, name))
        h = 1e-4 * sigma

        def at(v, name=name):
            return float(loglik(params._replace(noise=params.noise._replace(**{name: v}))))

        fd = (at(jnp.asarray(sigma + h)) - at(jnp.asarray(sigma - h))) / (2 * h)
        g = float(getattr(grad.noise, name))
        assert abs(fd) > 1.0  # the log-likelihood does depend on it
        np.testing.assert_allclose(g, fd, rtol=1e-5)


# ---------------------------------------------------------------------------------------------
# item 19


def _probs(dtype, **association):
    return {"filter": {"dtype": dtype}, "association": association}


# issue 18 item 19
@pytest.mark.parametrize(
    "key, value",
    [("gate_prob", 0.99999999), ("new_landmark_prob", 0.999999999), ("nav_gate_prob", 1 - 1e-9)],
)
def test_item19_probability_that_rounds_to_one_in_float32_is_refused(key, value):
    user = {"association": {key: value}}
    if key == "gate_prob":  # new_landmark_prob must stay >= gate_prob
        user["association"]["new_landmark_prob"] = 0.999999999
    # float64 represents it: accepted, and the filter gets a probability below 1
    cfg = config_mod.merge({**user, "filter": {"dtype": "float64"}})
    assert float(getattr(config_mod.filter_params(cfg), key)) < 1.0
    with pytest.raises(config_mod.ConfigError) as e:
        config_mod.merge({**user, "filter": {"dtype": "float32"}})
    message = str(e.value)
    assert f"association.{key}" in message and "float32" in message and "\n" not in message


# issue 18 item 19
def test_item19_probability_that_rounds_to_zero_and_legal_edges():
    with pytest.raises(config_mod.ConfigError, match=r"association\.nav_gate_prob.*float32"):
        config_mod.merge(_probs("float32", nav_gate_prob=1e-50))
    config_mod.merge(_probs("float64", nav_gate_prob=1e-50))
    # 1 switches the nav gate off: legal in both dtypes; the defaults are fine in float32
    for dtype in ("float32", "float64"):
        cfg = config_mod.merge(_probs(dtype, nav_gate_prob=1))
        assert cfg.association.nav_gate_prob == 1.0
    params = config_mod.filter_params(config_mod.merge(_probs("float32")))
    for key in ("gate_prob", "new_landmark_prob"):
        assert 0 < float(getattr(params, key)) < 1
    assert 0 < float(params.nav_gate_prob) <= 1  # 1: the gate off, the default


# ---------------------------------------------------------------------------------------------
# item 30: what now works


# issue 18 item 30
def test_item30_python_int_initial_state_builds_a_floating_belief_that_runs(small):
    ms, inputs, b_float = small
    b_int = F.init_belief([0, 0, 0], [1, 1, 1], 4)
    assert b_int.mean.dtype == jnp.asarray(1.0).dtype and b_int.cov.dtype == b_int.mean.dtype
    # the same belief from floats gives the same run
    x0 = [int(v) for v in np.round(ms["x0"])]
    std = [1, 1, 1, 1, 1]
    a = F.run_filter(F.default_params(), F.init_belief(x0, std, N_MAX), inputs)
    b = F.run_filter(F.default_params(), F.init_belief(np.float64(x0), np.ones(5), N_MAX), inputs)
    _assert_trees_equal(a, b)
    assert np.all(np.isfinite(np.asarray(a[1].pose)))


# issue 18 item 30
def test_item30_float_sonar_valid_and_mixed_belief_are_cast(small):
    _, inputs, b0 = small
    params = F.default_params()
    ref = F.run_filter(params, b0, inputs)
    as_float = inputs._replace(sonar_valid=inputs.sonar_valid.astype(jnp.float64))
    _assert_trees_equal(F.run_filter(params, b0, as_float), ref)
    # float32 mean with a float64 covariance: the belief's dtype is its mean's
    b32 = jax.tree.map(lambda a: a.astype(jnp.float32) if a.dtype == jnp.float64 else a, b0)
    mixed = b32._replace(cov=b32.cov.astype(jnp.float64), t=b32.t.astype(jnp.float64))
    final, out = F.run_filter(params, mixed, inputs)
    assert final.mean.dtype == final.cov.dtype == out.pose.dtype == jnp.float32
    _assert_trees_equal((final, out), F.run_filter(params, b32, inputs))


# issue 18 item 30
def test_item30_no_sonar_slots_runs_as_dead_reckoning(small):
    _, inputs, b0 = small
    params = F.default_params()
    t = inputs.dt.shape[0]
    empty = inputs._replace(
        sonar=jnp.zeros((t, 0, 2)),
        sonar_valid=jnp.zeros((t, 0), bool),
        sonar_id=jnp.zeros((t, 0), jnp.int32),
    )
    final, out = F.run_filter(params, b0, empty)
    assert out.assoc_kind.shape == (t, 0) and out.assoc_first_xy.shape == (t, 0, 2)
    # the same track as the filter with its returns switched off
    dr_final, dr = F.run_filter(params, b0, F.no_sonar(inputs))
    np.testing.assert_array_equal(np.asarray(out.pose), np.asarray(dr.pose))
    np.testing.assert_array_equal(np.asarray(final.cov), np.asarray(dr_final.cov))
    assert int(final.counts.new) == 0 and int(final.status) == 0
    # no_sonar(keep_slots=False) is that zero-slot run, with or without a leading axis
    final0, out0 = F.run_filter(params, b0, F.no_sonar(inputs, keep_slots=False))
    _assert_trees_equal((final0, out0), (final, out))
    batched = F.no_sonar(jax.tree.map(lambda a: jnp.stack([a, a]), inputs), keep_slots=False)
    assert batched.sonar.shape == (2, t, 0, 2) and batched.sonar_id.shape == (2, t, 0)

    # the dead-reckoning options keep only what a run without returns depends on: the same
    # track as the full options (sonar model, association, loop gate, exclusivity) give
    full = F.FilterOptions(
        association="jcbb",
        sonar_model="student_t",
        exclusive_returns=True,
        loop_gate=True,
        anchor="first",
        buffer=3,
        nav_gate_streak=2,
    )
    dr_opts = full.dead_reckoning()
    kept = (dr_opts.association, dr_opts.loop_gate, dr_opts.sonar_model, dr_opts.anchor)
    assert kept == ("nn", False, "gaussian", "nearest")
    assert dr_opts.nav_gate_streak == 2 and dr_opts.model == full.model
    twin = F.run_filter(params, b0, F.no_sonar(inputs, keep_slots=False), dr_opts)
    # two programs compiled from different options: equal to rounding (XLA may fuse the same
    # arithmetic differently; an option the run depended on would move the track by far more)
    np.testing.assert_allclose(
        np.asarray(twin[1].pose),
        np.asarray(F.run_filter(params, b0, F.no_sonar(inputs), full)[1].pose),
        rtol=1e-14,
        atol=1e-15,
    )


# issue 18 item 30
def test_item30_valid_call_equals_the_plain_scan_of_the_step_kernel(small):
    """The entry checks and casts change nothing for a valid call: run_filter equals the scan
    of :func:`jaxslam.step` it is defined as (compiled separately, here, from the kernel)."""
    _, inputs, b0 = small
    params = F.default_params()._replace(tentative_window=jnp.asarray(1.0))
    got = F.run_filter(params, b0, inputs, association="icnn")
    want = jax.jit(partial(_scan, association="icnn"))(params, b0, inputs)
    _assert_trees_equal(got, want)
    assert int(got[0].counts.fused) > 0


# issue 18 item 30
def test_item30_traced_invalid_params_set_a_status_bit(small):
    _, inputs, b0 = small
    bad = F.default_params()._replace(gate_prob=jnp.asarray(1.0))
    final, out = jax.jit(F.run_filter)(bad, b0, inputs)
    assert int(final.status) & F.RESULTS.INVALID_PARAMS
    assert np.all(np.asarray(out.status) & F.RESULTS.INVALID_PARAMS)
    good, _ = jax.jit(F.run_filter)(F.default_params(), b0, inputs)
    assert not int(good.status) & F.RESULTS.INVALID_PARAMS
    assert "INVALID_PARAMS" in F.RESULTS.__doc__ and "gate_prob" in F.RESULTS.describe(8)


# issue 18 item 30
def test_item30_throw_inside_jit_still_raises_naming_the_bits(small):
    _, inputs, b0 = small
    bad = inputs._replace(sonar_overflow=inputs.sonar_overflow.at[10].set(1))
    run = jax.jit(partial(F.run_filter, association="known", throw=True))
    with pytest.raises(Exception, match="RETURN_OVERFLOW"):
        jax.block_until_ready(run(F.default_params(), b0, bad))


# ---------------------------------------------------------------------------------------------
# item 30: what is refused, one case per sub-item


def _wrong_noise(p):
    return p._replace(noise=p.noise._replace(q_xy=jnp.ones(3)))


def _overflowing(inputs):
    return inputs._replace(sonar_overflow=inputs.sonar_overflow.at[10].set(1))


def _batched(tree):
    return jax.tree.map(lambda a: jnp.stack([a, a]), tree)


P = F.default_params
CASES = {
    # name: (call(inputs, b0), error type, pattern naming the argument)
    "n_max=0": (lambda i, b: F.init_belief([0, 0, 0], [1, 1, 1], 0), ValueError, r"n_max"),
    "n_max not int": (lambda i, b: F.init_belief([0, 0, 0], [1, 1, 1], 2.5), TypeError, r"n_max"),
    "wrong-shaped noise": (
        lambda i, b: F.run_filter(_wrong_noise(P()), b, i),
        ValueError,
        r"params\.noise\.q_xy has shape \(3,\), expected \(2,\)",
    ),
    "batched belief without vmap": (
        lambda i, b: F.run_filter(P(), _batched(b), i),
        ValueError,
        r"belief0\.mean .*jax\.vmap",
    ),
    "batched inputs without vmap": (
        lambda i, b: F.run_filter(P(), b, _batched(i)),
        ValueError,
        r"inputs\.dt .*jax\.vmap",
    ),
    "throw with a bad status": (
        lambda i, b: F.run_filter(P(), b, _overflowing(i), association="known", throw=True),
        F.FilterError,
        r"status 4 = RETURN_OVERFLOW \(a step had more returns than m_max",
    ),
    "inputs as a dict": (
        lambda i, b: F.run_filter(P(), b, i._asdict()),
        TypeError,
        r"inputs must be a jaxslam\.StepInputs, got dict",
    ),
    "step with inputs as a dict": (
        lambda i, b: F.step(P(), b, jax.tree.map(lambda a: a[0], i)._asdict()),
        TypeError,
        r"inputs must be a jaxslam\.StepInputs, got dict",
    ),
    "params as a dict": (
        lambda i, b: F.run_filter(P()._asdict(), b, i),
        TypeError,
        r"params must be a jaxslam\.FilterParams",
    ),
    "gate_prob 1": (
        lambda i, b: F.run_filter(P()._replace(gate_prob=1.0), b, i),
        ValueError,
        r"params\.gate_prob must lie in \(0, 1\)",
    ),
    "gate_prob 0": (
        lambda i, b: F.run_filter(P()._replace(gate_prob=0.0), b, i),
        ValueError,
        r"params\.gate_prob must lie in \(0, 1\)",
    ),
    "new_landmark_prob above 1": (
        lambda i, b: F.run_filter(P()._replace(new_landmark_prob=jnp.asarray(1.5)), b, i),
        ValueError,
        r"params\.new_landmark_prob must lie in \(0, 1\)",
    ),
    "gate_prob rounding to 1 in float32": (
        lambda i, b: F.run_filter(
            P(jnp.float32)._replace(gate_prob=0.99999999),
            jax.tree.map(lambda a: a.astype(jnp.float32) if a.dtype == jnp.float64 else a, b),
            i,
        ),
        ValueError,
        r"params\.gate_prob must lie in \(0, 1\), got 1\.0 \(as float32\)",
    ),
    "nav_gate_prob 0": (
        lambda i, b: F.run_filter(P()._replace(nav_gate_prob=0.0), b, i),
        ValueError,
        r"params\.nav_gate_prob must lie in \(0, 1\]",
    ),
    "max_nodes 0": (
        lambda i, b: F.run_filter(P(), b, i, max_nodes=0),
        ValueError,
        r"max_nodes must be at least 1",
    ),
    "traced nav_gate_streak": (
        lambda i, b: F.run_filter(P(), b, i, nav_gate_streak=jnp.asarray(5)),
        TypeError,
        r"nav_gate_streak must be a Python int",
    ),
    "initial_pose batch": (
        lambda i, b: F.init_belief(np.zeros((4, 3)), np.ones(3), 2),
        ValueError,
        r"initial_pose must have 3 or 5 entries, got shape \(4, 3\).*jax\.vmap",
    ),
}


# issue 18 item 30
@pytest.mark.parametrize("case", list(CASES))
def test_item30_bad_arguments_raise_errors_naming_the_argument(small, case):
    call, error, pattern = CASES[case]
    _, inputs, b0 = small
    with pytest.raises(error, match=pattern):
        jax.block_until_ready(call(inputs, b0))


class _Stop(Exception):
    pass


# issue 18 item 2
def test_item2_config_static_settings_reach_run_logs_and_montecarlo(tmp_path, monkeypatch):
    """The config's association.max_nodes / nav_gate_streak are no longer in the params: the
    command line's two filter drivers must pass them as static arguments (stopped before any
    compile)."""
    from jaxslam import cli, logs, montecarlo, pipeline, runner

    settings = {"max_nodes": 7, "nav_gate_streak": 2}
    cfg = config_mod.merge({"association": settings})
    seen = {}

    def record(name):
        def fake(*args, **kwargs):
            seen[name] = kwargs
            raise _Stop

        return fake

    monkeypatch.setattr(runner, "run_batch", record("run_batch"))
    imu = {"t": np.arange(5) * 0.1, "ax": np.zeros(5), "ay": np.zeros(5), "wz": np.zeros(5)}
    log = logs.MissionLog("m", {}, np.zeros(3), imu, None, None, None, None, None, None)
    with pytest.raises(_Stop):
        pipeline.run_logs([log], cfg)
    assert {k: getattr(seen["run_batch"]["options"], k) for k in settings} == settings

    monkeypatch.setattr(montecarlo, "run_montecarlo", record("run_montecarlo"))
    path = tmp_path / "c.json"
    path.write_text(config_mod.dumps({"association": settings}))
    out = tmp_path / "mc"
    with pytest.raises(_Stop):
        cli.main(["montecarlo", "--scenario", "no_loop", "--missions", "1", "--out", str(out),
                  "--config", str(path)])  # fmt: skip
    assert {k: getattr(seen["run_montecarlo"]["options"], k) for k in settings} == settings
