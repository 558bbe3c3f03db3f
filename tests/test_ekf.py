"""Tests for jaxslam.ekf against the independent numpy reference and textbook identities.

Most tests share the padded shapes T=60 steps, M=3 returns, N_max=10 landmark slots so the
compiled kernels are reused across tests.
"""

from __future__ import annotations

from functools import partial

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxslam import ekf as F
from jaxslam import models
from jaxslam.contracts import Assoc, step_inputs
from jaxslam.ekf import RESULTS
from tests import missions
from tests import reference_ekf as ref

T, M, N_MAX = 60, 3, 10
TOL = 1e-9


# ------------------------------------------------------------------------------------------
# Helpers
# ------------------------------------------------------------------------------------------


def make_mission(seed, steps=T, m=M, **kw):
    """random_mission with compass counts 0/1/2 (its default) and DVL counts 0/1/2."""
    ms = missions.random_mission(seed, steps=steps, m=m, **kw)
    k = np.arange(steps)
    ms["dvl_count"] = np.where(k % 3 == 1, 1 + (k % 2), 0)
    return ms


def belief0_for(ms, n_max=N_MAX, dtype=None):
    return F.init_belief(ms["x0"], np.sqrt(np.diag(ms["P0"])), n_max, dtype=dtype)


def run_ref(ms, params, P0=None, **options):
    noise = {k: np.asarray(v, np.float64) for k, v in params.noise._asdict().items()}
    return ref.run_reference(
        ms["x0"],
        ms["P0"] if P0 is None else P0,
        ms["dt"],
        ms["u"],
        ms["compass"],
        ms["compass_count"],
        ms["dvl"],
        ms["dvl_count"],
        ms["sonar_range"],
        ms["sonar_bearing"],
        ms["sonar_id"],
        ms["sonar_valid"],
        noise,
        **options,
    )


@partial(jax.jit, static_argnames=("association", "jacobians", "nav_gate_streak"))
def scan_beliefs(
    params,
    belief0,
    inputs,
    association="known",
    jacobians="standard",
    nav_gate_streak=F.NAV_GATE_STREAK,
):
    """Like run_filter, but also returns the full belief after every step."""

    def body(b, inp):
        nb, out = F.step(
            params,
            b,
            inp,
            association=association,
            jacobians=jacobians,
            nav_gate_streak=nav_gate_streak,
        )
        return nb, (nb, out)

    return jax.lax.scan(body, belief0, inputs)


def belief_at(beliefs, k):
    return jax.tree_util.tree_map(lambda a: a[k], beliefs)


def assert_matches_reference(beliefs, outs, refs, tol=TOL):
    mean, cov = np.asarray(beliefs.mean), np.asarray(beliefs.cov)
    active, label = np.asarray(beliefs.active), np.asarray(beliefs.label)
    loglik = np.asarray(outs.loglik)
    assert mean.shape[0] == len(refs)
    for k, r in enumerate(refs):
        n_lm = len(r["landmark_ids"])
        n = 5 + 2 * n_lm
        assert active[k].sum() == n_lm and active[k, :n_lm].all(), k
        np.testing.assert_array_equal(label[k, :n_lm], r["landmark_ids"])
        np.testing.assert_allclose(mean[k, :n], r["x"], rtol=tol, atol=tol, err_msg=f"step {k}")
        np.testing.assert_allclose(cov[k, :n, :n], r["P"], rtol=tol, atol=tol, err_msg=f"step {k}")
        np.testing.assert_allclose(loglik[k], r["loglik"], rtol=tol, atol=tol, err_msg=f"step {k}")
        # inactive slots are exactly zero
        assert np.all(mean[k, n:] == 0.0), k
        assert np.all(cov[k, n:, :] == 0.0) and np.all(cov[k, :, n:] == 0.0), k


def assert_psd(P, sym_rtol=1e-12):
    P = np.asarray(P, np.float64)
    scale = np.abs(P).max()
    assert np.abs(P - np.swapaxes(P, -1, -2)).max() <= sym_rtol * scale
    assert np.linalg.eigvalsh(0.5 * (P + np.swapaxes(P, -1, -2))).min() > 0


def assert_beliefs_equal(a, b, fields=("mean", "cov", "active", "label", "t")):
    for f in fields:
        np.testing.assert_array_equal(np.asarray(getattr(a, f)), np.asarray(getattr(b, f)), f)


def dense_active(belief):
    n = 5 + 2 * int(np.asarray(belief.active).sum())
    return np.asarray(belief.mean)[:n], np.asarray(belief.cov)[:n, :n]


# The references have no compass/DVL outlier gate (it has tests of its own below) and keep
# every landmark (the paper's filter: tentative_window 0, not the library's 15 s default).
PARAMS = F.default_params()._replace(
    nav_gate_prob=jnp.asarray(1.0), tentative_window=jnp.asarray(0.0)
)


# ------------------------------------------------------------------------------------------
# Against the dense numpy reference
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("seed", "clutter"), [(0, 0.1), (1, 0.1), (2, 0.3), (3, 0.0), (4, 0.2)])
def test_every_step_matches_reference(seed, clutter):
    ms = make_mission(seed, clutter=clutter)
    assert set(np.unique(ms["compass_count"])) == {0, 1, 2}
    assert set(np.unique(ms["dvl_count"])) == {0, 1, 2}
    if clutter > 0:  # clutter returns (id -1, valid) are present and must be rejected
        assert np.any(ms["sonar_valid"] & (ms["sonar_id"] < 0))
    refs = run_ref(ms, PARAMS)
    final, (beliefs, outs) = scan_beliefs(PARAMS, belief0_for(ms), missions.to_inputs(ms))
    assert len(refs[-1]["landmark_ids"]) >= 5  # the map really grows
    assert_matches_reference(beliefs, outs, refs)
    # the per-step outputs agree with the full belief
    np.testing.assert_array_equal(np.asarray(outs.pose), np.asarray(beliefs.mean)[:, :5])
    np.testing.assert_array_equal(np.asarray(outs.pose_cov), np.asarray(beliefs.cov)[:, :5, :5])
    assert int(final.status) == 0
    n_clutter = np.sum(ms["sonar_valid"] & (ms["sonar_id"] < 0))
    assert int(final.counts.rejected) == n_clutter
    assert int(final.counts.new) == len(refs[-1]["landmark_ids"])
    assert int(final.counts.fused) + int(final.counts.new) == np.sum(
        ms["sonar_valid"] & (ms["sonar_id"] >= 0)
    )


def test_run_filter_matches_reference_with_other_noise():
    ms = make_mission(5, clutter=0.1)
    noise = PARAMS.noise._replace(
        q_xy=jnp.array([0.05, 0.02]),
        q_phi=jnp.asarray(0.01),
        r_range=jnp.asarray(0.2),
        r_bearing=jnp.asarray(0.03),
        r_vel=jnp.array([0.05, 0.01]),
    )
    params = PARAMS._replace(noise=noise)
    refs = run_ref(ms, params)
    final, out = F.run_filter(params, belief0_for(ms), missions.to_inputs(ms), association="known")
    x, P = dense_active(final)
    np.testing.assert_allclose(x, refs[-1]["x"], rtol=TOL, atol=TOL)
    np.testing.assert_allclose(P, refs[-1]["P"], rtol=TOL, atol=TOL)
    np.testing.assert_allclose(np.asarray(out.loglik), [r["loglik"] for r in refs], atol=TOL)
    for k in range(0, T, 7):
        np.testing.assert_allclose(np.asarray(out.pose[k]), refs[k]["x"][:5], atol=TOL)
        np.testing.assert_allclose(np.asarray(out.pose_cov[k]), refs[k]["P"][:5, :5], atol=TOL)


# ------------------------------------------------------------------------------------------
# Linear special case: a plain Kalman filter
# ------------------------------------------------------------------------------------------


def nav_only_inputs(rng, compass, dvl, count=2):
    steps = compass.shape[0]
    return step_inputs(
        jnp.full(steps, 0.2, jnp.float64),
        np.zeros((steps, 3)),
        compass=compass,
        compass_count=np.full(steps, count),
        dvl=dvl,
        dvl_count=np.full(steps, count),
        sonar=rng.uniform(1, 5, (steps, M, 2)),
        sonar_valid=np.zeros((steps, M), bool),
    )


def test_linear_case_equals_kalman_filter():
    """phi = 0 exactly known (zero variance, q_phi = 0, no yaw rate) and zero controls: eq. (2)
    is linear, x' = x + dt vx, y' = y + dt vy, and compass + DVL is a linear measurement."""
    rng = np.random.default_rng(0)
    dt = 0.2
    compass = 0.01 * rng.standard_normal(T)
    dvl = np.array([1.0, 0.2]) + 0.05 * rng.standard_normal((T, 2))
    inputs = nav_only_inputs(rng, compass, dvl)
    noise = PARAMS.noise._replace(q_phi=jnp.asarray(0.0))
    params = PARAMS._replace(noise=noise)
    x0 = np.array([1.0, -2.0, 0.0, 0.8, 0.1])
    std0 = np.array([0.3, 0.2, 0.0, 0.1, 0.1])
    _, (beliefs, outs) = scan_beliefs(params, F.init_belief(x0, std0, N_MAX), inputs)

    _, f_mat = ref.predict_pose(x0, dt, 0.0, 0.0, 0.0)
    sig = np.array([0.01, 0.01, 0.0, 0.005, 0.005])
    q_mat = np.diag(sig**2 * dt)
    h_mat = np.eye(5)[2:5]
    r = np.array([np.deg2rad(1.0), 0.02, 0.02])
    r_mat = np.diag(r**2 / 2)  # two averaged readings per step
    zs = np.column_stack([compass, dvl])
    means, covs = ref.kalman_filter(x0, np.diag(std0**2), f_mat, q_mat, h_mat, r_mat, zs)
    np.testing.assert_allclose(np.asarray(beliefs.mean)[:, :5], np.array(means), atol=TOL)
    np.testing.assert_allclose(np.asarray(beliefs.cov)[:, :5, :5], np.array(covs), atol=TOL)
    assert np.all(np.asarray(beliefs.mean)[:, 2] == 0.0)
    assert np.all(np.asarray(outs.dof_nav) == 3)

    # with an uncertain heading the [phi, vx, vy] marginal is still exactly linear: F = I,
    # Q = diag(q_phi^2, q_v^2) dt, H = I (the position block does not feed back into it)
    params = PARAMS
    std0 = np.array([0.3, 0.2, 0.05, 0.1, 0.1])
    _, (beliefs, _) = scan_beliefs(params, F.init_belief(x0, std0, N_MAX), inputs)
    sig3 = np.array([0.001, 0.005, 0.005])
    means, covs = ref.kalman_filter(
        x0[2:], np.diag(std0[2:] ** 2), np.eye(3), np.diag(sig3**2 * dt), np.eye(3), r_mat, zs
    )
    np.testing.assert_allclose(np.asarray(beliefs.mean)[:, 2:5], np.array(means), atol=TOL)
    np.testing.assert_allclose(np.asarray(beliefs.cov)[:, 2:5, 2:5], np.array(covs), atol=TOL)


# ------------------------------------------------------------------------------------------
# Long run: symmetry and positive definiteness
# ------------------------------------------------------------------------------------------


def long_mission(steps, m=2, n_landmarks=4, seed=0):
    """Vectorised numpy mission: a vehicle circling four landmarks at constant speed."""
    rng = np.random.default_rng(seed)
    dt, w, v = 0.2, 0.1, np.array([1.0, 0.05])
    phi = 0.3 + w * dt * np.arange(steps + 1)
    step_xy = dt * np.column_stack(
        [
            v[0] * np.cos(phi[:-1]) - v[1] * np.sin(phi[:-1]),
            v[0] * np.sin(phi[:-1]) + v[1] * np.cos(phi[:-1]),
        ]
    )
    xy = np.cumsum(step_xy, axis=0)  # pose after each step, starting at the origin
    phi = phi[1:]
    centre = xy.mean(axis=0)
    landmarks = centre + np.array([[6.0, 0.0], [-6.0, 1.0], [0.5, 7.0], [-1.0, -6.5]])[:n_landmarks]
    ids = (np.arange(steps)[:, None] + np.arange(m)[None, :] * 2) % n_landmarks
    d = landmarks[ids] - xy[:, None, :]
    rng_ = np.hypot(d[..., 0], d[..., 1]) + 0.05 * rng.standard_normal((steps, m))
    bearing = (
        np.arctan2(d[..., 1], d[..., 0]) - phi[:, None] + 0.01 * rng.standard_normal((steps, m))
    )
    clutter = rng.random((steps, m)) < 0.05
    rng_ = np.where(clutter, rng.uniform(1, 10, (steps, m)), rng_)
    ids = np.where(clutter, -1, ids)
    k = np.arange(steps)
    ms = dict(
        x0=np.array([0.0, 0.0, 0.3, v[0], v[1]]),
        P0=np.diag([0.1, 0.1, 0.01, 0.01, 0.01]) ** 2,
        dt=np.full(steps, dt),
        u=np.column_stack([np.zeros(steps), np.zeros(steps), np.full(steps, w)])
        + 0.001 * rng.standard_normal((steps, 3)),
        compass=ref.wrap_angle(phi + 0.01 * rng.standard_normal(steps)),
        compass_count=np.where(k % 5 == 0, 1, 0),
        dvl=v + 0.02 * rng.standard_normal((steps, 2)),
        dvl_count=np.where(k % 2 == 0, 1, 0),
        sonar_range=rng_,
        sonar_bearing=ref.wrap_angle(bearing),
        sonar_id=ids,
        sonar_valid=rng.random((steps, m)) < 0.9,
    )
    return ms, np.column_stack([xy, phi]), landmarks


def test_covariance_stays_symmetric_pd_over_100k_steps():
    steps = 100_000
    ms, truth, _ = long_mission(steps)
    final, out = F.run_filter(
        PARAMS, belief0_for(ms, n_max=4), missions.to_inputs(ms), association="known"
    )
    assert int(final.status) == 0
    assert int(final.counts.failed_updates) == 0
    assert bool(np.asarray(final.active).all())
    assert_psd(final.cov)
    pose_cov = np.asarray(out.pose_cov)[::997]
    for P in pose_cov:
        assert_psd(P)
    assert np.all(np.isfinite(np.asarray(out.pose)))
    # and the estimate is still tracking the truth (a loose sanity bound, not a tuning check)
    err = np.asarray(out.pose)[:, :2] - truth[:, :2]
    assert np.abs(err).max() < 1.0


# ------------------------------------------------------------------------------------------
# Tracing / transformations
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype, rank", [(jnp.float64, 3), (jnp.float64, 8), (jnp.float32, 8)])
def test_symmetric_rank_update_matches_dense_numpy(dtype, rank):
    rng = np.random.default_rng(rank)
    n = 41
    a = rng.normal(size=(n, n))
    p, u, v = a @ a.T, rng.normal(size=(rank, n)), rng.normal(size=(rank, n))
    out = np.asarray(
        jax.jit(F.symmetric_rank_update)(
            jnp.asarray(p, dtype), jnp.asarray(u, dtype), jnp.asarray(v, dtype)
        )
    )
    ref = p - u.T @ v - v.T @ u
    eps = np.finfo(dtype).eps
    scale = np.abs(p).max() + 2 * rank * np.abs(u).max() * np.abs(v).max()
    assert np.abs(out - ref).max() <= 20 * eps * scale
    assert np.abs(out - out.T).max() <= 20 * eps * scale  # symmetric up to rounding


def test_no_retrace_for_new_parameter_values(monkeypatch):
    traces = []
    real_step = F.step

    def counting_step(*args, **kwargs):
        traces.append(1)
        return real_step(*args, **kwargs)

    monkeypatch.setattr(F, "step", counting_step)
    # shapes used by no other test, so the first call must trace
    ms1 = make_mission(11, steps=23, m=2, n_landmarks=5)
    ms2 = make_mission(12, steps=23, m=2, n_landmarks=5)
    b0 = belief0_for(ms1, n_max=7)
    f = partial(F.run_filter, association="nn")
    _, out1 = f(PARAMS, b0, missions.to_inputs(ms1))
    n_traces = len(traces)
    assert n_traces >= 1
    noise2 = jax.tree_util.tree_map(lambda a: a * 1.7, PARAMS.noise)
    f64 = partial(jnp.asarray, dtype=jnp.float64)  # same dtype / weak type as default_params
    params2 = F.FilterParams(noise2, gate_prob=f64(0.9), new_landmark_prob=f64(0.999))
    _, out2 = f(params2, b0, missions.to_inputs(ms1))
    _, out3 = f(params2._replace(gate_prob=f64(0.5)), b0, missions.to_inputs(ms2))
    assert len(traces) == n_traces
    # the new values were used (not baked in as constants)
    assert not np.allclose(np.asarray(out1.loglik), np.asarray(out2.loglik))
    assert not np.allclose(np.asarray(out2.loglik), np.asarray(out3.loglik))


NOISE_LEAVES = [
    ("q_xy", 0),
    ("q_xy", 1),
    ("q_phi", None),
    ("q_v", 0),
    ("q_v", 1),
    ("r_range", None),
    ("r_bearing", None),
    ("r_heading", None),
    ("r_vel", 0),
    ("r_vel", 1),
]


def test_loglik_gradient_matches_finite_differences():
    ms = make_mission(6, clutter=0.1)
    b0 = belief0_for(ms)
    inputs = missions.to_inputs(ms)

    def total_loglik(noise):
        _, out = F.run_filter(PARAMS._replace(noise=noise), b0, inputs, association="known")
        return jnp.sum(out.loglik)

    grad = jax.jit(jax.grad(total_loglik))(PARAMS.noise)
    for leaf in grad:
        assert np.all(np.isfinite(np.asarray(leaf)))

    def f(noise):  # evaluated outside the gradient's jit (reuses the compiled run_filter)
        _, out = F.run_filter(PARAMS._replace(noise=noise), b0, inputs, association="known")
        return np.sum(np.asarray(out.loglik))

    scale = max(float(np.abs(np.asarray(g)).max()) for g in grad)
    for name, idx in NOISE_LEAVES:
        value = getattr(PARAMS.noise, name)
        h = 1e-5 * float(value if idx is None else value[idx])

        def shifted(delta, name=name, idx=idx, value=value):
            new = value + delta if idx is None else value.at[idx].add(delta)
            return float(f(PARAMS.noise._replace(**{name: new})))

        fd = (shifted(h) - shifted(-h)) / (2 * h)
        g = getattr(grad, name)
        g = float(g if idx is None else g[idx])
        np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-9 * scale, err_msg=f"{name}[{idx}]")


def test_jit_of_vmap_over_missions_equals_separate_runs():
    """jit(vmap(run_filter)) over two missions and two parameter sets equals running each."""
    ms = [make_mission(s, clutter=0.1) for s in (7, 8)]
    inputs = [missions.to_inputs(x) for x in ms]
    b0 = belief0_for(ms[0])  # same x0 / P0 for both
    doubled = PARAMS._replace(noise=jax.tree_util.tree_map(lambda a: 2 * a, PARAMS.noise))
    params = [PARAMS, doubled]
    stack = partial(jax.tree_util.tree_map, lambda *a: jnp.stack(a))
    run = partial(F.run_filter, association="known")

    @jax.jit
    def batched(params, belief0, inputs):
        final, out = jax.vmap(run, in_axes=(0, None, 0))(params, belief0, inputs)
        return final, out, jnp.sum(out.loglik, axis=1)

    final_b, out_b, ll_b = batched(stack(*params), b0, stack(*inputs))
    for i in range(2):
        final, out = run(params[i], b0, inputs[i])
        leaves = jax.tree_util.tree_leaves((final, out))
        leaves_b = jax.tree_util.tree_leaves((final_b, out_b))
        for a, b in zip(leaves, leaves_b, strict=True):
            np.testing.assert_allclose(np.asarray(b)[i], np.asarray(a), rtol=1e-10, atol=1e-12)
        # and against the reference, so the two lanes really are different missions / params
        refs = run_ref(ms[i], params[i])
        np.testing.assert_allclose(float(ll_b[i]), sum(r["loglik"] for r in refs), rtol=1e-10)
        x, P = dense_active(jax.tree_util.tree_map(lambda a, i=i: a[i], final_b))
        np.testing.assert_allclose(x, refs[-1]["x"], rtol=TOL, atol=TOL)
        np.testing.assert_allclose(P, refs[-1]["P"], rtol=TOL, atol=TOL)


def test_float32_agrees_with_float64():
    """Bounds: pose/landmark means within 1e-3 (abs), covariances within 1e-6 (abs), per-step
    log-likelihood within 1e-2, on a 60-step mission (observed errors are ~100x smaller)."""
    ms = make_mission(0, clutter=0.1)
    f64, o64 = F.run_filter(PARAMS, belief0_for(ms), missions.to_inputs(ms), association="known")
    f32, o32 = F.run_filter(
        F.default_params(jnp.float32)._replace(
            nav_gate_prob=jnp.asarray(1.0, jnp.float32),
            tentative_window=jnp.asarray(0.0, jnp.float32),
        ),
        belief0_for(ms, dtype=jnp.float32),
        missions.to_inputs(ms, jnp.float32),
        association="known",
    )
    for leaf in jax.tree_util.tree_leaves((f32, o32)):
        assert leaf.dtype != jnp.float64
    assert f32.mean.dtype == jnp.float32 and o32.loglik.dtype == jnp.float32
    assert int(f32.status) == 0
    np.testing.assert_array_equal(np.asarray(f32.active), np.asarray(f64.active))
    np.testing.assert_allclose(np.asarray(f32.mean, np.float64), np.asarray(f64.mean), atol=1e-3)
    np.testing.assert_allclose(np.asarray(f32.cov, np.float64), np.asarray(f64.cov), atol=1e-6)
    np.testing.assert_allclose(
        np.asarray(o32.loglik, np.float64), np.asarray(o64.loglik), atol=1e-2
    )
    np.testing.assert_allclose(np.asarray(o32.pose, np.float64), np.asarray(o64.pose), atol=1e-3)


# ------------------------------------------------------------------------------------------
# Invalid readings, overflow, status
# ------------------------------------------------------------------------------------------


def test_nan_readings_are_skipped_and_counted():
    ms = make_mission(0, clutter=0.1)
    bad, absent = {k: np.copy(v) for k, v in ms.items()}, {k: np.copy(v) for k, v in ms.items()}
    # compass NaN alone (no DVL at step 2), with DVL present (step 4), DVL NaN alone (step 7),
    # DVL NaN with compass present (step 10)
    for k in (2, 4):
        assert ms["compass_count"][k] > 0
        bad["compass"][k] = np.nan
        absent["compass_count"][k] = 0
    for k in (7, 10):
        assert ms["dvl_count"][k] > 0
        bad["dvl"][k] = np.nan
        absent["dvl_count"][k] = 0
    assert ms["dvl_count"][2] == 0 and ms["dvl_count"][4] > 0 and ms["compass_count"][10] > 0
    # sonar: a NaN range, a NaN bearing and a non-positive range on valid returns
    valid_known = np.argwhere(ms["sonar_valid"] & (ms["sonar_id"] >= 0))
    picks = [tuple(valid_known[i]) for i in (3, 20, 40)]
    bad["sonar_range"][picks[0]] = np.nan
    bad["sonar_bearing"][picks[1]] = np.nan
    bad["sonar_range"][picks[2]] = -1.0
    for p in picks:
        absent["sonar_valid"][p] = False
    b0 = belief0_for(ms)
    f_bad, (bel_bad, out_bad) = scan_beliefs(PARAMS, b0, missions.to_inputs(bad))
    f_abs, (bel_abs, out_abs) = scan_beliefs(PARAMS, b0, missions.to_inputs(absent))
    assert_beliefs_equal(bel_bad, bel_abs)
    np.testing.assert_array_equal(np.asarray(out_bad.loglik), np.asarray(out_abs.loglik))
    assert int(f_bad.counts.invalid) == 4 + 3
    assert int(f_abs.counts.invalid) == 0
    kinds = np.asarray(out_bad.assoc_kind)
    for p in picks:
        assert kinds[p] == Assoc.INVALID
    assert int(f_bad.status) == 0
    # and the skipped run is the reference run without those readings
    assert_matches_reference(bel_bad, out_bad, run_ref(absent, PARAMS))


def first_landmarks(ms, n_max):
    """ids that take the n_max slots (known association) and the returns that overflow."""
    mapped, overflow = [], []
    for k in range(ms["dt"].shape[0]):
        seen_new = set()
        for j in range(ms["sonar_id"].shape[1]):
            lid = int(ms["sonar_id"][k, j])
            if not ms["sonar_valid"][k, j] or lid < 0 or lid in mapped or lid in seen_new:
                continue
            seen_new.add(lid)
            if len(mapped) < n_max:
                mapped.append(lid)
            else:
                overflow.append((k, j))
    return mapped, overflow


def test_landmark_capacity_overflow():
    n_max = N_MAX
    ms = make_mission(0, clutter=0.1, n_landmarks=14)
    mapped, overflow = first_landmarks(ms, n_max)
    assert len(overflow) > 0
    inputs = missions.to_inputs(ms)
    b0 = belief0_for(ms, n_max=n_max)
    final, out = F.run_filter(PARAMS, b0, inputs, association="known")
    assert int(final.counts.landmark_overflow) == len(overflow)
    assert int(final.status) & RESULTS.LANDMARK_OVERFLOW
    assert not int(final.status) & RESULTS.UPDATE_FAILED
    kinds = np.asarray(out.assoc_kind)
    expected = np.zeros_like(kinds, bool)
    for p in overflow:
        expected[p] = True
    np.testing.assert_array_equal(kinds == Assoc.MAP_FULL, expected)
    assert np.all(np.asarray(out.assoc_slot)[expected] == -1)
    first = min(k for k, _ in overflow)
    status = np.asarray(out.status)
    assert np.all(status[:first] == 0) and np.all(status[first:] & RESULTS.LANDMARK_OVERFLOW)
    assert bool(np.asarray(final.active).all())
    np.testing.assert_array_equal(np.asarray(final.label), mapped)
    assert_psd(final.cov)
    # the overflowing returns changed nothing but counters: same as never receiving them
    reduced = {k: np.copy(v) for k, v in ms.items()}
    for p in overflow:
        reduced["sonar_valid"][p] = False
    final_r, out_r = F.run_filter(PARAMS, b0, missions.to_inputs(reduced), association="known")
    assert_beliefs_equal(final, final_r, fields=("mean", "cov", "active", "label", "obs_count"))
    np.testing.assert_array_equal(np.asarray(out.loglik), np.asarray(out_r.loglik))
    assert int(final_r.status) == 0
    refs = run_ref(reduced, PARAMS)
    x, P = dense_active(final)
    np.testing.assert_allclose(x, refs[-1]["x"], rtol=TOL, atol=TOL)
    np.testing.assert_allclose(P, refs[-1]["P"], rtol=TOL, atol=TOL)


def test_return_overflow_is_counted():
    ms = make_mission(1, clutter=0.1)
    inputs = missions.to_inputs(ms)
    extra = np.zeros(T, np.int32)
    extra[[5, 6, 30]] = [2, 1, 4]
    final, out = F.run_filter(
        PARAMS,
        belief0_for(ms),
        inputs._replace(sonar_overflow=jnp.asarray(extra)),
        association="known",
    )
    clean, _ = F.run_filter(PARAMS, belief0_for(ms), inputs, association="known")
    assert int(final.counts.return_overflow) == 7
    assert int(final.status) == RESULTS.RETURN_OVERFLOW
    status = np.asarray(out.status)
    assert np.all(status[:5] == 0) and np.all(status[5:] == RESULTS.RETURN_OVERFLOW)
    assert_beliefs_equal(final, clean)


def test_throw_raises_only_on_nonzero_status():
    ms = make_mission(1, clutter=0.1)
    inputs = missions.to_inputs(ms)
    run = partial(F.run_filter, association="known", throw=True)
    final, _ = run(PARAMS, belief0_for(ms), inputs)  # status 0: no error
    jax.block_until_ready(final)
    assert int(final.status) == 0
    bad = inputs._replace(sonar_overflow=inputs.sonar_overflow.at[10].set(1))
    # equinox's runtime error; depending on the jax version it surfaces wrapped in a
    # ValueError / XlaRuntimeError raised from the host callback
    errors = (eqx.EquinoxRuntimeError, ValueError, RuntimeError)
    with pytest.raises(errors, match="jaxslam: filter status is not SUCCESSFUL"):
        jax.block_until_ready(run(PARAMS, belief0_for(ms), bad))


def test_padding_steps_leave_belief_unchanged():
    ms = make_mission(2, clutter=0.1)
    full = missions.to_inputs(ms)
    rng = np.random.default_rng(0)
    # real steps 0..19, 10 padding steps, real steps 20..39, 10 padding steps
    order = np.r_[np.arange(20), np.full(10, -1), np.arange(20, 40), np.full(10, -1)]
    real = order >= 0
    src = np.where(real, order, 0)
    padded = jax.tree_util.tree_map(lambda a: jnp.asarray(np.asarray(a)[src]), full)
    pad = jnp.asarray(~real)
    padded = padded._replace(
        dt=jnp.where(pad, 0.0, padded.dt),
        control=jnp.where(pad[:, None], jnp.asarray(rng.normal(size=(T, 3))), padded.control),
        compass=jnp.where(pad, jnp.asarray(rng.normal(size=T)), padded.compass),
        compass_count=jnp.where(pad, 0, padded.compass_count),
        dvl_count=jnp.where(pad, 0, padded.dvl_count),
        sonar_valid=jnp.where(pad[:, None], False, padded.sonar_valid),
        sonar_id=jnp.where(pad[:, None], 7, padded.sonar_id),
    )
    b0 = belief0_for(ms)
    _, (bel_p, out_p) = scan_beliefs(PARAMS, b0, padded)
    _, (bel_f, _) = scan_beliefs(PARAMS, b0, full)
    exact = ("mean", "active", "label", "first_seen_t", "first_seen_pose", "obs_count", "t")
    for i in np.flatnonzero(~real):
        now, before = belief_at(bel_p, i), belief_at(bel_p, i - 1)
        assert_beliefs_equal(now, before, fields=exact + ("status",))
        for a, b in zip(now.counts, before.counts, strict=True):
            assert int(a) == int(b)
        # dt = 0 predict re-symmetrises the pose block, which can move entries by a few ulps
        # of P's scale (the Joseph update leaves P symmetric only up to rounding); no more
        scale = float(np.abs(np.asarray(before.cov)).max())
        np.testing.assert_allclose(
            np.asarray(now.cov), np.asarray(before.cov), rtol=1e-14, atol=1e-14 * scale
        )
        assert float(out_p.loglik[i]) == 0.0
        assert int(out_p.dof_nav[i]) == 0 and int(out_p.dof_sonar[i]) == 0
        assert np.all(np.asarray(out_p.assoc_kind[i]) == Assoc.NONE)
    # the real steps are those of the unpadded run
    for i in np.flatnonzero(real):
        now, want = belief_at(bel_p, i), belief_at(bel_f, order[i])
        assert_beliefs_equal(now, want, fields=("active", "label", "t", "status", "obs_count"))
        np.testing.assert_allclose(
            np.asarray(now.mean), np.asarray(want.mean), rtol=1e-12, atol=1e-13
        )
        np.testing.assert_allclose(
            np.asarray(now.cov), np.asarray(want.cov), rtol=1e-12, atol=1e-16
        )


@pytest.mark.parametrize(
    "bad",
    [
        lambda x: x._replace(control=x.control[:, :2]),
        lambda x: x._replace(compass=x.compass[:, None]),
        lambda x: x._replace(dvl=jnp.zeros((x.dt.shape[0], 3))),
        lambda x: x._replace(dvl_count=x.dvl_count[:-1]),
        lambda x: x._replace(sonar_valid=x.sonar_valid[:, :-1]),
        lambda x: x._replace(sonar_id=x.sonar_id[:, :, None]),
        lambda x: x._replace(sonar_overflow=jnp.zeros(())),
        lambda x: jax.tree_util.tree_map(lambda a: a[0], x),  # no time axis
    ],
    ids=["control", "compass", "dvl", "dvl_count", "sonar_valid", "sonar_id", "overflow", "no_t"],
)
def test_shape_errors_raise_at_trace_time(bad):
    ms = make_mission(0, steps=8)
    inputs = bad(missions.to_inputs(ms))
    run = partial(F.run_filter, association="known")
    with pytest.raises(ValueError):
        jax.eval_shape(run, PARAMS, belief0_for(ms), inputs)


def test_belief_shape_error_raises():
    ms = make_mission(0, steps=8)
    b0 = belief0_for(ms)
    with pytest.raises(ValueError, match=r"belief0\.cov has shape \(24, 24\), expected \(25, 25\)"):
        jax.eval_shape(
            partial(F.run_filter, association="known"),
            PARAMS,
            b0._replace(cov=b0.cov[:-1, :-1]),
            missions.to_inputs(ms),
        )
    with pytest.raises(ValueError):
        F.init_belief(np.zeros(4), np.ones(4), 3)


def test_failed_sonar_update_keeps_last_good_belief():
    """r_range = NaN makes every joint sonar S non-finite: the sonar updates are skipped,
    UPDATE_FAILED is set, and the belief is exactly the one without sonar (finite)."""
    ms = make_mission(3, clutter=0.1)
    inputs = missions.to_inputs(ms)
    start, _ = F.run_filter(PARAMS, belief0_for(ms), inputs, association="known")
    assert bool(np.asarray(start.active)[:8].all())  # every landmark is mapped: no NEW returns
    bad_params = PARAMS._replace(noise=PARAMS.noise._replace(r_range=jnp.asarray(jnp.nan)))
    f_bad, (bel_bad, out_bad) = scan_beliefs(bad_params, start, inputs)
    f_ok, (bel_ok, _) = scan_beliefs(PARAMS, start, F.no_sonar(inputs))
    assert_beliefs_equal(bel_bad, bel_ok, fields=("mean", "cov", "active", "t"))
    assert np.all(np.isfinite(np.asarray(bel_bad.mean))) and np.all(
        np.isfinite(np.asarray(bel_bad.cov))
    )
    fused_steps = np.any(ms["sonar_valid"] & (ms["sonar_id"] >= 0), axis=1)
    assert int(f_bad.counts.failed_updates) == int(start.counts.failed_updates) + fused_steps.sum()
    assert int(f_bad.status) & RESULTS.UPDATE_FAILED
    status = np.asarray(out_bad.status)
    first = int(np.argmax(fused_steps))
    assert np.all(status[:first] & RESULTS.UPDATE_FAILED == 0)
    assert np.all(status[first:] & RESULTS.UPDATE_FAILED)
    assert np.all(np.asarray(out_bad.nis_sonar) == 0.0)
    assert_psd(dense_active(f_bad)[1])


def negative_variance_run():
    """Nav-only run from a belief whose heading variance is -1: S of every compass update is
    indefinite (DVL-only updates stay fine). Returns the run and the reference run with the
    failing steps' nav readings removed."""
    rng = np.random.default_rng(1)
    compass = 0.01 * rng.standard_normal(T)
    dvl = np.array([1.0, 0.2]) + 0.05 * rng.standard_normal((T, 2))
    inputs = nav_only_inputs(rng, compass, dvl, count=1)
    with_compass = np.arange(T) % 4 == 0
    inputs = inputs._replace(compass_count=jnp.asarray(with_compass.astype(np.int32)))
    x0 = np.array([0.0, 0.0, 0.0, 1.0, 0.2])
    b0 = F.init_belief(x0, np.full(5, 0.1), N_MAX)
    b0 = b0._replace(cov=b0.cov.at[2, 2].set(-1.0))
    final, (bel, out) = scan_beliefs(PARAMS, b0, inputs)
    P0 = np.diag(np.full(5, 0.01))
    P0[2, 2] = -1.0
    refm = dict(
        x0=x0,
        dt=np.full(T, 0.2),
        u=np.zeros((T, 3)),
        compass=compass,
        compass_count=np.zeros(T, int),
        dvl=dvl,
        dvl_count=np.where(with_compass, 0, 1),
        sonar_range=np.zeros((T, M)),
        sonar_bearing=np.zeros((T, M)),
        sonar_id=np.full((T, M), -1),
        sonar_valid=np.zeros((T, M), bool),
    )
    return final, bel, out, run_ref(refm, PARAMS, P0=P0), with_compass


def test_failed_nav_update_with_negative_variance():
    final, bel, out, refs, failing = negative_variance_run()
    assert int(final.status) == RESULTS.UPDATE_FAILED
    assert int(final.counts.failed_updates) == failing.sum()
    status = np.asarray(out.status)
    assert np.all(status == RESULTS.UPDATE_FAILED)  # the very first step fails (sticky bit)
    assert np.all(np.isfinite(np.asarray(bel.mean))) and np.all(np.isfinite(np.asarray(bel.cov)))
    np.testing.assert_allclose(np.asarray(bel.mean)[:, :5], [r["x"] for r in refs], atol=TOL)
    np.testing.assert_allclose(np.asarray(bel.cov)[:, :5, :5], [r["P"] for r in refs], atol=TOL)
    assert np.all(np.asarray(out.nis_nav)[failing] == 0.0)
    ll = np.asarray(out.loglik)
    np.testing.assert_allclose(
        ll[~failing], np.array([r["loglik"] for r in refs])[~failing], rtol=TOL, atol=TOL
    )


def test_failed_update_contributes_no_loglik():
    _, _, out, refs, failing = negative_variance_run()
    np.testing.assert_array_equal(np.asarray(out.dof_nav)[failing], 0)
    np.testing.assert_allclose(
        np.asarray(out.loglik)[failing], np.array([r["loglik"] for r in refs])[failing], atol=TOL
    )


# ------------------------------------------------------------------------------------------
# Nearest-neighbour association
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("method", ["nn", "icnn", "jcbb"])
@pytest.mark.parametrize("seed", [0, 2, 7, 11])
def test_unknown_association_equals_known_on_clean_mission(seed, method):
    ms = make_mission(seed, clutter=0.0, n_landmarks=6)
    lms = ms["landmarks"]
    sep = np.hypot(*(lms[:, None, :] - lms[None, :, :]).transpose(2, 0, 1))
    sep = sep[~np.eye(len(lms), dtype=bool)].min()
    assert sep > 3.0, sep  # premise: well separated (seed 4, at 0.85 m, does not qualify)
    b0, inputs = belief0_for(ms), missions.to_inputs(ms)
    f_nn, out_nn = F.run_filter(PARAMS, b0, inputs, association=method)
    f_kn, out_kn = F.run_filter(PARAMS, b0, inputs, association="known")
    np.testing.assert_array_equal(np.asarray(out_nn.assoc_kind), np.asarray(out_kn.assoc_kind))
    np.testing.assert_array_equal(np.asarray(out_nn.assoc_slot), np.asarray(out_kn.assoc_slot))
    kinds = np.asarray(out_nn.assoc_kind)
    assert np.sum(kinds == Assoc.FUSED) > 50
    assert np.all(kinds[ms["sonar_valid"]] != Assoc.REJECTED)
    # the fused slot holds the true id
    label = np.asarray(f_nn.label)
    fused = kinds == Assoc.FUSED
    np.testing.assert_array_equal(
        label[np.asarray(out_nn.assoc_slot)[fused]], ms["sonar_id"][fused]
    )
    np.testing.assert_allclose(np.asarray(f_nn.mean), np.asarray(f_kn.mean), atol=1e-12)


def _by_label(belief):
    """{true id: (slot mean, slot cov rows over pose + that slot)} of the active landmarks."""
    mean, cov = np.asarray(belief.mean), np.asarray(belief.cov)
    out = {}
    for slot in np.flatnonzero(np.asarray(belief.active)):
        idx = [0, 1, 2, 3, 4, 5 + 2 * slot, 6 + 2 * slot]
        out[int(belief.label[slot])] = (mean[idx], cov[np.ix_(idx, idx)])
    return out


@pytest.mark.parametrize("method", ["nn", "icnn", "jcbb"])
def test_tentative_landmark_never_reobserved_is_marginalized_out(method):
    """A clutter return far from everything starts a landmark; never seen again, it is removed
    after the window, and then the belief is exactly that of the run without the return (a
    landmark that was never fused carries no information about the rest)."""
    ms = make_mission(3, clutter=0.0, n_landmarks=6, steps=80)
    window = 2.0
    params = PARAMS._replace(tentative_window=jnp.asarray(window))
    with_clutter = {k: np.copy(v) for k, v in ms.items()}
    k0 = 20
    free = np.flatnonzero(~ms["sonar_valid"][k0])
    if free.size == 0:
        free = np.array([ms["sonar_valid"].shape[1] - 1])
        with_clutter["sonar_id"][k0, free[0]] = -1
    j = free[0]
    with_clutter["sonar_range"][k0, j] = 60.0  # far beyond every landmark
    with_clutter["sonar_bearing"][k0, j] = 2.5
    with_clutter["sonar_valid"][k0, j] = True
    with_clutter["sonar_id"][k0, j] = -1
    clean = {k: np.copy(v) for k, v in with_clutter.items()}
    clean["sonar_valid"][k0, j] = False
    b0 = belief0_for(ms)
    fa, out_a = F.run_filter(params, b0, missions.to_inputs(with_clutter), association=method)
    fb, out_b = F.run_filter(params, b0, missions.to_inputs(clean), association=method)
    assert int(out_a.assoc_kind[k0, j]) == Assoc.NEW
    assert int(fa.counts.removed) == int(fb.counts.removed) + 1
    # gone within the window (+1 step), and its slot is all zeros
    slot = int(out_a.assoc_slot[k0, j])
    t0, dt = float(out_a.t[k0]), float(ms["dt"][0])
    gone = np.asarray(out_a.t) > t0 + window + dt
    extra = np.asarray(out_a.n_landmarks) - np.asarray(out_b.n_landmarks)
    assert np.all(extra[gone] == 0) and extra[k0] == 1
    assert slot >= 0
    a, b = _by_label(fa), _by_label(fb)
    assert set(a) == set(b) and -1 not in a
    for lid in b:
        np.testing.assert_allclose(a[lid][0], b[lid][0], atol=1e-10)
        np.testing.assert_allclose(a[lid][1], b[lid][1], atol=1e-10)
    np.testing.assert_allclose(np.asarray(fa.cov[:5, :5]), np.asarray(fb.cov[:5, :5]), atol=1e-12)


def test_tentative_window_zero_keeps_every_landmark():
    ms = make_mission(5, clutter=0.3, n_landmarks=6)
    b0, inputs = belief0_for(ms, n_max=60), missions.to_inputs(ms)
    f0, _ = F.run_filter(PARAMS, b0, inputs, association="icnn")
    f1, _ = F.run_filter(
        PARAMS._replace(tentative_window=jnp.asarray(0.5)), b0, inputs, association="icnn"
    )
    assert int(f0.counts.removed) == 0
    assert int(f1.counts.removed) > 0
    assert int(jnp.sum(f1.active)) < int(jnp.sum(f0.active))
    # slots are reused after removals; the landmark numbers stay unique, in creation order
    uid = np.asarray(f1.uid)[np.asarray(f1.active)]
    assert len(set(uid)) == len(uid) and uid.max() < int(f1.counts.new)
    assert np.all(np.asarray(f1.uid)[~np.asarray(f1.active)] == -1)
    # a removed slot is exactly zero in the mean and in its rows and columns
    n_max = f1.active.shape[0]
    for slot in range(n_max):
        if not bool(f1.active[slot]):
            rows = [5 + 2 * slot, 6 + 2 * slot]
            assert np.all(np.asarray(f1.cov)[rows] == 0) and np.all(np.asarray(f1.mean)[rows] == 0)


# ------------------------------------------------------------------------------------------
# Loop detector in gate mode
# ------------------------------------------------------------------------------------------


def _detector(**kw):
    from jaxslam import loop_closure

    return loop_closure.default_detector(jnp.float64)._replace(
        **{k: jnp.asarray(v, jnp.float64) for k, v in kw.items()}
    )


def test_gate_mode_without_old_landmarks_equals_monitor_mode():
    ms = make_mission(2, clutter=0.1, n_landmarks=6)
    b0, inputs = belief0_for(ms), missions.to_inputs(ms)
    f_mon, o_mon = F.run_filter(PARAMS, b0, inputs, association="icnn")
    f_gate, o_gate = F.run_filter(
        PARAMS, b0, inputs, association="icnn", loop_gate=_detector(dt2=1e9)
    )
    np.testing.assert_array_equal(np.asarray(o_gate.assoc_kind), np.asarray(o_mon.assoc_kind))
    np.testing.assert_allclose(np.asarray(f_gate.mean), np.asarray(f_mon.mean), atol=1e-12)
    assert not np.any(np.asarray(o_gate.loop_detected))


@pytest.mark.parametrize("anchor", ["first", "nearest"])
def test_gate_mode_fuses_old_landmarks_only_in_a_loop(anchor):
    ms = make_mission(2, clutter=0.0, n_landmarks=6, steps=120)
    b0, inputs = belief0_for(ms), missions.to_inputs(ms)
    dt2 = 4.0
    _, o_mon = F.run_filter(PARAMS, b0, inputs, association="icnn")
    # No loop can be detected (dt1 beyond the mission): old landmarks are never fused.
    never = _detector(dt1=1e9, dt2=dt2)
    f_no, o_no = F.run_filter(
        PARAMS, b0, inputs, association="icnn", loop_gate=never, anchor=anchor
    )
    kinds, t = np.asarray(o_no.assoc_kind), np.asarray(o_no.t)
    first = np.asarray(o_no.assoc_first_t)
    fused = kinds == Assoc.FUSED
    assert fused.any()
    assert np.all(t[:, None].repeat(kinds.shape[1], 1)[fused] - first[fused] <= dt2 + 1e-9)
    mon_old = (np.asarray(o_mon.assoc_kind) == Assoc.FUSED) & (
        t[:, None] - np.asarray(o_mon.assoc_first_t) > dt2
    )
    assert mon_old.any()  # premise: monitor mode does fuse old landmarks
    # Loops allowed anywhere (no deviation limit): old landmarks are fused from the first loop.
    always = _detector(dt1=0.0, dt2=dt2, dt3=1e9, dist=1e9)
    _, o_yes = F.run_filter(PARAMS, b0, inputs, association="icnn", loop_gate=always, anchor=anchor)
    detected = np.asarray(o_yes.loop_detected)
    assert detected.sum() == 1  # dt3 = inf: exactly one loop
    k = int(np.argmax(detected))
    after = np.arange(len(t)) >= k
    np.testing.assert_array_equal(
        np.asarray(o_yes.assoc_kind)[after] == Assoc.FUSED,
        np.asarray(o_mon.assoc_kind)[after] == Assoc.FUSED,
    )


# ------------------------------------------------------------------------------------------
# First-estimates Jacobians and the compass / DVL outlier gate
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [3, 4])
def test_fej_matches_the_reference(seed):
    ms = make_mission(seed)
    inputs = missions.to_inputs(ms)
    _, (beliefs, outs) = scan_beliefs(PARAMS, belief0_for(ms), inputs, jacobians="fej")
    refs = run_ref(ms, PARAMS, fej=True)
    assert len(refs[-1]["landmark_ids"]) >= 3
    assert_matches_reference(beliefs, outs, refs)
    # ... and FEJ is not the standard EKF in disguise
    standard = run_ref(ms, PARAMS)
    assert np.abs(refs[-1]["P"] - standard[-1]["P"]).max() > 1e-6
    for k in range(0, T, 10):
        n = 5 + 2 * len(refs[k]["landmark_ids"])
        assert_psd(np.asarray(beliefs.cov[k])[:n, :n])


def test_fej_through_run_filter_equals_the_step_scan():
    ms = make_mission(5)
    inputs = missions.to_inputs(ms)
    final, _ = F.run_filter(PARAMS, belief0_for(ms), inputs, association="known", jacobians="fej")
    _, (beliefs, _) = scan_beliefs(PARAMS, belief0_for(ms), inputs, jacobians="fej")
    np.testing.assert_array_equal(np.asarray(final.cov), np.asarray(beliefs.cov[-1]))
    with pytest.raises(ValueError, match="jacobians"):
        F.run_filter(PARAMS, belief0_for(ms), inputs, jacobians="first")


def spiked_mission(seed):
    """A mission whose DVL and compass carry 10-sigma spikes at known steps."""
    ms = make_mission(seed)
    k = np.arange(T)
    ms["compass_count"] = np.where(k % 2 == 0, 1, 0)
    ms["dvl_count"] = np.where(k % 2 == 1, 1, 0)
    r_vel = np.asarray(PARAMS.noise.r_vel)
    r_heading = float(PARAMS.noise.r_heading)
    dvl_spikes = [21, 35, 47]
    compass_spikes = [30, 50]
    for j in dvl_spikes:
        ms["dvl"][j] += 10 * r_vel * np.array([1.0, -1.0]) * 3
    for j in compass_spikes:
        ms["compass"][j] += 10 * r_heading * 3
    return ms, dvl_spikes, compass_spikes


@pytest.mark.parametrize("seed", [0, 1])
def test_nav_gate_rejects_spikes_and_matches_the_reference(seed):
    ms, dvl_spikes, compass_spikes = spiked_mission(seed)
    params = PARAMS._replace(nav_gate_prob=jnp.asarray(1.0 - 1e-6))
    inputs = missions.to_inputs(ms)
    _, (beliefs, outs) = scan_beliefs(params, belief0_for(ms), inputs)
    refs = run_ref(ms, params, nav_gate_prob=1.0 - 1e-6)
    assert_matches_reference(beliefs, outs, refs)
    rejected = np.asarray(beliefs.counts.nav_rejected)
    dof_c, dof_v = np.asarray(outs.dof_compass), np.asarray(outs.dof_dvl)
    for j in dvl_spikes:
        assert dof_v[j] == 0 and rejected[j] > rejected[j - 1], j
    for j in compass_spikes:
        assert dof_c[j] == 0 and rejected[j] > rejected[j - 1], j
    # the spikes are the only readings dropped
    assert int(rejected[-1]) == len(dvl_spikes) + len(compass_spikes)
    # without the gate the spikes are fused and the reference agrees on that too
    _, (open_b, open_o) = scan_beliefs(PARAMS, belief0_for(ms), inputs)
    assert int(open_b.counts.nav_rejected[-1]) == 0
    assert_matches_reference(open_b, open_o, run_ref(ms, PARAMS))


def test_per_sensor_nis_is_each_sensors_own_innovation_statistic():
    """nis_compass = nu^2 / (P_phiphi + r^2) and nis_dvl = nu' (P_vv + R)^-1 nu on the predicted
    belief, summing to the joint NIS only when the cross-covariance vanishes."""
    ms = make_mission(6)
    ms["compass_count"][:] = 1
    ms["dvl_count"][:] = 2
    inputs = missions.to_inputs(ms)
    _, (beliefs, outs) = scan_beliefs(PARAMS, belief0_for(ms), inputs)
    refs = run_ref(ms, PARAMS)
    r_h = float(PARAMS.noise.r_heading)
    r_v = np.asarray(PARAMS.noise.r_vel)
    for k in (1, 17, 40):
        x_prev, p_prev = refs[k - 1]["x"], refs[k - 1]["P"]
        pose, f_mat = ref.predict_pose(x_prev[:5], ms["dt"][k], *ms["u"][k])
        p_pred = f_mat @ p_prev[:5, :5] @ f_mat.T + np.diag(
            np.array([0.01, 0.01, 0.001, 0.005, 0.005]) ** 2 * ms["dt"][k]
        )
        nu_c = ref.wrap_angle(ms["compass"][k] - pose[2])
        np.testing.assert_allclose(outs.nis_compass[k], nu_c**2 / (p_pred[2, 2] + r_h**2), 1e-9)
        nu_v = ms["dvl"][k] - pose[3:5]
        s_v = p_pred[3:5, 3:5] + np.diag(r_v**2 / 2)
        np.testing.assert_allclose(outs.nis_dvl[k], nu_v @ np.linalg.solve(s_v, nu_v), 1e-9)
        assert outs.dof_compass[k] == 1 and outs.dof_dvl[k] == 2
    assert np.all(np.asarray(outs.nis_compass)[np.asarray(outs.dof_compass) == 0] == 0)


def test_nav_gate_takes_a_persistent_shift_after_the_streak():
    """A lasting 30-sigma DVL shift (a speed step the prediction missed): the first
    nav_gate_streak readings are rejected, the following ones taken whatever their NIS until
    the estimate has followed and they pass on their own; the reference does the same."""
    ms = make_mission(2)
    k = np.arange(T)
    ms["dvl_count"] = np.ones(T, int)
    ms["compass_count"] = np.where(k % 2 == 0, 1, 0)
    ms["dvl"][20:] += 30 * np.asarray(PARAMS.noise.r_vel)
    params = PARAMS._replace(nav_gate_prob=jnp.asarray(1.0 - 1e-6))
    _, (beliefs, outs) = scan_beliefs(
        params, belief0_for(ms), missions.to_inputs(ms), nav_gate_streak=3
    )
    refs = run_ref(ms, params, nav_gate_prob=1.0 - 1e-6, nav_gate_streak=3)
    assert_matches_reference(beliefs, outs, refs)
    dof_v = np.asarray(outs.dof_dvl)
    assert np.all(dof_v[20:23] == 0) and dof_v[23] == 2  # three rejected, then taken
    assert np.all(dof_v[:20] == 2)
    streak = np.asarray(beliefs.nav_streak)[:, 1]
    assert list(streak[19:24]) == [0, 1, 2, 3, 4]  # still failing the gate at step 23
    # the estimate has followed to the new speed (without the streak it never would)
    v_end = np.asarray(beliefs.mean)[-1, 3:5]
    assert np.abs(v_end - ms["dvl"][-1]).max() < 0.15  # the shift is 0.6 m/s
    locked, _ = F.run_filter(
        params, belief0_for(ms), missions.to_inputs(ms), association="known", nav_gate_streak=10**6
    )
    assert int(locked.counts.nav_rejected) == T - 20  # locked out: every later DVL rejected
    assert np.abs(np.asarray(locked.mean)[3:5] - ms["dvl"][-1]).max() > 0.45


def test_fej_prediction_keeps_a_global_rotation_unobservable():
    """The FEJ property itself (Huang et al. 2008), independent of the reference: with P the
    outer product of the rotation direction N = [J p, 1, 0, 0] at the first estimate p(k|k-1)
    and no process noise, the FEJ prediction gives the rotation direction at p(k+1|k); the
    standard EKF, linearised at p(k|k), does not once an update has moved the estimate."""
    jmat = np.array([[0.0, -1.0], [1.0, 0.0]])
    prior = np.array([2.0, -1.0, 0.4, 1.0, 0.2])  # x(k|k-1)
    updated = prior + np.array([0.3, -0.2, 0.05, 0.1, -0.05])  # x(k|k), after updates
    n_k = np.concatenate([jmat @ prior[:2], [1.0, 0.0, 0.0]])
    b = F.init_belief(updated, np.zeros(5), 2)
    b = b._replace(cov=b.cov.at[:5, :5].set(np.outer(n_k, n_k)), prior_pose=jnp.asarray(prior))
    noise = PARAMS.noise._replace(q_xy=jnp.zeros(2), q_phi=jnp.asarray(0.0), q_v=jnp.zeros(2))
    u, dt = jnp.asarray([0.1, -0.05, 0.2]), jnp.asarray(0.5)
    for jac, holds in (("fej", True), ("standard", False)):
        nb = F.predict(noise, b, u, dt, jacobians=jac)
        n_next = np.concatenate([jmat @ np.asarray(nb.mean[:2]), [1.0, 0.0, 0.0]])
        same = np.allclose(np.asarray(nb.cov[:5, :5]), np.outer(n_next, n_next), atol=1e-12)
        assert same == holds, jac
        np.testing.assert_allclose(np.asarray(nb.prior_pose), np.asarray(nb.mean[:5]))
    # and the FEJ sonar Jacobians annihilate the rotation direction of pose and landmark
    lm = np.array([8.0, 3.0])
    h_pose, h_lm = (np.asarray(a) for a in models.sonar_jacobians(prior[:3], lm))
    np.testing.assert_allclose(
        h_pose @ np.concatenate([jmat @ prior[:2], [1.0]]) + h_lm @ (jmat @ lm), 0, atol=1e-12
    )


def test_is_tentative_matches_an_elementwise_rule_on_jax_and_numpy():
    rng = np.random.default_rng(5)
    active = rng.random(40) < 0.7
    obs = rng.integers(0, 4, 40)
    for window in (0.0, 15.0):
        # element by element: mapped, seen at most once, window on
        expected = [
            bool(a) and n in (0, 1) and window > 0 for a, n in zip(active, obs, strict=True)
        ]
        np.testing.assert_array_equal(F.is_tentative(active, obs, window), expected)
        got = F.is_tentative(jnp.asarray(active), jnp.asarray(obs), jnp.asarray(window))
        np.testing.assert_array_equal(np.asarray(got), expected)


@pytest.mark.parametrize("gyro_bias", [False, True])
def test_heading_noise_from_turns_adds_q_turn_squared_times_the_measured_rate(gyro_bias):
    from jaxslam import smoother
    from jaxslam.contracts import FilterOptions, NavModel

    model = NavModel(gyro_bias=gyro_bias)
    noise = PARAMS.noise._replace(heading_turn_std=jnp.asarray(0.2))
    belief = F.init_belief(
        jnp.array([1.0, -2.0, 0.4, 0.3, 0.05]),
        jnp.array([0.1, 0.1, 0.05, 0.02, 0.02]),
        4,
        model=model,
        noise=noise,
    )
    if gyro_bias:  # a bias estimate far from 0: Q must use the measured rate, not w - b
        belief = belief._replace(mean=belief.mean.at[5].set(0.5))
    control, dt = jnp.array([0.1, 0.0, -0.6]), jnp.asarray(0.1)
    on = F.predict(noise, belief, control, dt, model=model)
    off = F.predict(
        noise._replace(heading_turn_std=jnp.asarray(0.0)), belief, control, dt, model=model
    )
    np.testing.assert_array_equal(np.asarray(on.mean), np.asarray(off.mean))
    extra = np.zeros_like(np.asarray(on.cov))
    extra[2, 2] = 0.2**2 * 0.6 * 0.1  # q_turn^2 |w| dt, w the IMU's (measured) rate
    np.testing.assert_allclose(np.asarray(on.cov - off.cov), extra, rtol=1e-12, atol=1e-17)
    # the smoother recomputes the filter's prediction with the same process noise
    nd = belief.nav_dim
    steps = step_inputs(jnp.stack([dt, dt]), jnp.stack([control, control]))
    mean = jnp.stack([belief.mean[:nd], on.mean[:nd]])
    cov = jnp.stack([belief.cov[:nd, :nd], on.cov[:nd, :nd]])
    chain = smoother.causal_chain(
        PARAMS._replace(noise=noise), steps, mean, cov, FilterOptions(model=model)
    )
    np.testing.assert_allclose(
        np.asarray(chain.predicted_cov[1]), np.asarray(on.cov[:nd, :nd]), rtol=1e-12, atol=1e-15
    )
