"""The bias states of the navigation block (``FilterOptions.model``, :class:`NavModel`) and the
position fixes: finite-difference Jacobians of the augmented models, one-step updates against
dense numpy formulas written out by hand, reasoning checks on small missions simulated here in
numpy (a constant compass bias, a DVL scale), the observability of a compass bias, a vmapped
batch mixing missions with and without fixes, and the paper's model unchanged when every bias
state is off."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxslam import ekf as F
from jaxslam import models
from jaxslam.contracts import BIAS_STATES, FilterOptions, NavModel, step_inputs

jax.config.update("jax_enable_x64", True)

ALL = NavModel(compass_bias=True, dvl_scale=True, gyro_bias=True, dvl_misalignment=True)
COMPASS = NavModel(compass_bias=True)
DEG = np.pi / 180
STEPS, DT, M, N_MAX = 240, 0.5, 2, 24
KNOWN = FilterOptions(association="known")


def _params(**noise):
    p = F.default_params()._replace(tentative_window=jnp.asarray(0.0))
    return p._replace(noise=p.noise._replace(**{k: jnp.asarray(v) for k, v in noise.items()}))


# ---------------------------------------------------------------------------------------------
# Models


def _central(f, x, h=1e-6):
    cols = []
    for i in range(x.shape[0]):
        e = np.zeros_like(x)
        e[i] = h
        cols.append((np.asarray(f(x + e)) - np.asarray(f(x - e))) / (2 * h))
    return np.stack(cols, axis=1)


@pytest.mark.parametrize(
    "model", [ALL, COMPASS, NavModel(gyro_bias=True, dvl_scale=True), NavModel()]
)
def test_model_jacobians_match_central_differences(model):
    rng = np.random.default_rng(0)
    nav = np.concatenate([[1.0, -2.0, 0.7, 1.3, 0.2], rng.normal(0, 0.05, model.n_bias)])
    control, dt = np.array([0.05, -0.02, 0.04]), 0.3
    f = np.asarray(models.nav_motion_jacobian(nav, control, dt, model))
    f_fd = _central(jax.jit(lambda x: models.nav_motion(x, control, dt, model)), nav)
    np.testing.assert_allclose(f, f_fd, atol=1e-8)
    h = np.asarray(models.nav_measurement_jacobian(nav, model))
    h_fd = _central(jax.jit(lambda x: models.nav_measurement(x, model)), nav)
    np.testing.assert_allclose(h, h_fd, atol=1e-8)
    assert f.shape == (model.nav_dim, model.nav_dim) and h.shape == (3, model.nav_dim)


def test_models_written_out():
    """The augmented models against their formulas, and the paper's when every bias is off."""
    b_w, b_c, s, m = 0.01, 0.05, 0.02, 0.03
    nav = np.array([1.0, 2.0, 0.4, 1.5, 0.1, b_w, b_c, s, m])
    control, dt = np.array([0.1, 0.0, 0.2]), 0.5
    moved = np.asarray(models.nav_motion(nav, control, dt, ALL))
    # the velocity entries are what the DVL sees, u = (1 + s) R(m) v_body: the position moves
    # with v_body = R(m)^T u / (1 + s), u by the IMU's acceleration, the rest as the paper's
    rot = np.array([[np.cos(m), -np.sin(m)], [np.sin(m), np.cos(m)]])
    body = rot.T @ nav[3:5] / (1 + s)
    paper = np.asarray(models.motion(np.r_[nav[:3], body], control - [0, 0, b_w], dt))
    expect = np.r_[paper[:3], nav[3:5] + control[:2] * dt, nav[5:]]
    np.testing.assert_allclose(moved, expect, atol=1e-15)
    z = np.asarray(models.nav_measurement(nav, ALL))
    np.testing.assert_allclose(z, [0.4 + b_c, *nav[3:5]], atol=1e-15)
    # with the scale and misalignment states off the velocity entries are the body velocity
    gyro = NavModel(gyro_bias=True, compass_bias=True)
    nav2 = nav[:7]
    moved = np.asarray(models.nav_motion(nav2, control, dt, gyro))
    paper = np.asarray(models.motion(nav2[:5], control - [0, 0, b_w], dt))
    np.testing.assert_allclose(moved, np.r_[paper, nav2[5:]], atol=1e-15)
    pose = jnp.asarray(nav[:5])
    off = NavModel()
    np.testing.assert_array_equal(
        models.nav_motion(pose, control, dt, off), models.motion(pose, control, dt)
    )
    np.testing.assert_array_equal(models.nav_measurement(pose, off), models.nav(pose))
    q = np.asarray(
        models.process_noise_cov(
            jnp.ones(2), jnp.asarray(2.0), jnp.ones(2), 0.5, jnp.asarray([3.0, 0.0])
        )
    )
    np.testing.assert_array_equal(np.diag(q), 0.5 * np.array([1, 1, 4, 1, 1, 9, 0]))
    assert [ALL.index(b) for b in BIAS_STATES] == [5, 6, 7, 8]


# ---------------------------------------------------------------------------------------------
# One step against dense numpy


def _belief(model, rng, n_max=3):
    noise = F.default_noise()._replace(compass_bias_std=jnp.asarray(0.07))
    b = F.init_belief(
        np.array([1.0, 2.0, 0.4, 1.2, 0.1]),
        [0.3, 0.4, 0.05, 0.1, 0.08],
        n_max,
        model=model,
        noise=noise,
    )
    nd = model.nav_dim
    a = rng.normal(0, 0.1, (nd, nd))
    cov = b.cov.at[:nd, :nd].set(a @ a.T + np.diag(np.asarray(b.cov).diagonal()[:nd]))
    mean = b.mean.at[5:nd].set(rng.normal(0, 0.02, model.n_bias))
    return b._replace(mean=mean, cov=cov)


def test_init_belief_bias_states():
    noise = F.default_noise()._replace(dvl_scale_std=jnp.asarray(0.03))
    b = F.init_belief([0.0, 0.0, 0.1, 1.0, 0.0], [1, 1, 0.1, 0.1, 0.1], 4, model=ALL, noise=noise)
    assert b.nav_dim == 9 and b.mean.shape == (17,) and b.bias.shape == (4,)
    n = F.default_noise()
    expect = [n.gyro_bias_std, n.compass_bias_std, 0.03, n.dvl_misalignment_std]
    np.testing.assert_allclose(np.diag(np.asarray(b.cov))[5:9], np.square(expect))
    assert np.all(np.asarray(b.bias) == 0) and b.landmarks.shape == (4, 2)
    # the initial standard deviation is traced: a gradient reaches it
    g = jax.grad(
        lambda s: F.init_belief(
            b.pose, jnp.ones(5), 2, model=COMPASS, noise=n._replace(compass_bias_std=s)
        ).cov[5, 5]
    )(0.1)
    assert np.isclose(g, 0.2)
    plain = F.init_belief([0.0, 0.0, 0.1], [1, 1, 0.1], 4)
    assert plain.nav_dim == 5 and plain.bias.shape == (0,)


def test_nav_update_with_every_bias_against_a_dense_update():
    """update_nav with all four bias states: the EKF update written out in numpy, H by hand
    (the DVL reads the velocity entries, which hold (1 + s) R(m) v_body)."""
    rng = np.random.default_rng(1)
    b = _belief(ALL, rng)
    x, p = np.asarray(b.mean), np.asarray(b.cov)
    phi, ux, uy, b_c = x[2], x[3], x[4], x[6]
    pred = np.array([phi + b_c, ux, uy])
    h = np.zeros((3, p.shape[0]))
    h[0, 2] = h[0, 6] = 1.0
    h[1, 3] = h[2, 4] = 1.0
    z = pred + np.array([0.02, -0.03, 0.01])
    r = np.diag([0.01**2, 0.02**2 / 2, 0.02**2 / 2])  # the DVL reading is the mean of 2
    noise = F.default_noise()._replace(r_heading=jnp.asarray(0.01))
    new, nis, dof, loglik, _ = F.update_nav(noise, b, z[0], 1, z[1:], 2, model=ALL)
    s_mat = h @ p @ h.T + r
    k = p @ h.T @ np.linalg.inv(s_mat)
    nu = z - pred
    np.testing.assert_allclose(np.asarray(new.mean), x + k @ nu, atol=1e-12)
    i_kh = np.eye(p.shape[0]) - k @ h
    np.testing.assert_allclose(np.asarray(new.cov), i_kh @ p @ i_kh.T + k @ r @ k.T, atol=1e-12)
    assert int(dof) == 3
    np.testing.assert_allclose(float(nis), nu @ np.linalg.solve(s_mat, nu), rtol=1e-10)
    expect_ll = -0.5 * (nu @ np.linalg.solve(s_mat, nu) + np.log(np.linalg.det(2 * np.pi * s_mat)))
    np.testing.assert_allclose(float(loglik), expect_ll, rtol=1e-10)


def test_predict_with_bias_states_against_a_dense_prediction():
    rng = np.random.default_rng(2)
    model = NavModel(gyro_bias=True, compass_bias=True)
    b = _belief(model, rng)
    b = b._replace(
        mean=b.mean.at[7:9].set([3.0, 4.0]),
        cov=b.cov.at[7:9, :].set(0.01).at[:, 7:9].set(0.01).at[7:9, 7:9].set(np.eye(2)),
        active=b.active.at[0].set(True),
    )
    noise = F.default_noise()._replace(
        gyro_bias_walk=jnp.asarray(0.003), compass_bias_walk=jnp.asarray(0.002)
    )
    control, dt = np.array([0.1, -0.05, 0.2]), 0.4
    new = F.predict(noise, b, control, dt, model=model)
    x, p = np.asarray(b.mean), np.asarray(b.cov)
    f = np.eye(p.shape[0])
    f[:7, :7] = np.asarray(models.nav_motion_jacobian(x[:7], control, dt, model))
    assert f[2, 5] == -dt  # the heading's rate is w - b_w
    q = np.zeros_like(p)
    q[:7, :7] = np.diag(np.square([0.01, 0.01, 0.001, 0.005, 0.005, 0.003, 0.002]) * dt)
    np.testing.assert_allclose(np.asarray(new.cov), f @ p @ f.T + q, atol=1e-14)
    expect = np.asarray(models.motion(x[:5], control - [0, 0, x[5]], dt))
    np.testing.assert_allclose(np.asarray(new.mean[:5]), expect, atol=1e-14)
    np.testing.assert_array_equal(np.asarray(new.mean[5:]), x[5:])


def test_fix_update_against_a_dense_update():
    rng = np.random.default_rng(3)
    b = _belief(COMPASS, rng)
    x, p = np.asarray(b.mean), np.asarray(b.cov)
    fix, std, count = np.array([1.3, 1.6]), 0.5, 4
    new, nis, dof, ll = F.update_fix(b, jnp.asarray(fix), jnp.asarray(std), jnp.asarray(count))
    h = np.zeros((2, p.shape[0]))
    h[0, 0] = h[1, 1] = 1
    r = np.eye(2) * std**2 / count
    s_mat = h @ p @ h.T + r
    k = p @ h.T @ np.linalg.inv(s_mat)
    nu = fix - x[:2]
    np.testing.assert_allclose(np.asarray(new.mean), x + k @ nu, atol=1e-12)
    np.testing.assert_allclose(np.asarray(new.cov), p - k @ s_mat @ k.T, atol=1e-12)
    d2 = nu @ np.linalg.solve(s_mat, nu)
    assert int(dof) == 2 and np.isclose(float(nis), d2)
    assert np.isclose(float(ll), -0.5 * (d2 + np.log(np.linalg.det(2 * np.pi * s_mat))))
    for bad in ([np.nan, 1.0], [1.0, np.inf]):
        skipped, nis, dof, ll = F.update_fix(b, jnp.asarray(bad), jnp.asarray(std), jnp.asarray(1))
        assert int(dof) == 0 and float(nis) == 0 and float(ll) == 0
        assert int(skipped.counts.invalid) == 1 and int(skipped.status) == 0
        np.testing.assert_array_equal(np.asarray(skipped.cov), p)
    skipped, *_ = F.update_fix(b, jnp.asarray(fix), jnp.asarray(np.nan), jnp.asarray(1))
    assert int(skipped.counts.invalid) == 1
    none, *_ = F.update_fix(b, jnp.asarray([np.nan, np.nan]), jnp.asarray(1.0), jnp.asarray(0))
    assert int(none.counts.invalid) == 0  # no fix this step: nothing is invalid
    np.testing.assert_array_equal(np.asarray(none.mean), x)


# ---------------------------------------------------------------------------------------------
# Small missions simulated here (numpy, noise-free truth, the default sensor noise)


def _simulate(
    seed=0,
    *,
    turn=0.015,
    speed=1.5,
    compass_bias=0.0,
    dvl_scale=0.0,
    gyro_bias=0.0,
    landmarks=True,
    fixes=(),
    fix_std=0.5,
    phi0=0.3,
):
    """A vehicle at ``speed`` turning at ``turn`` rad/s, its compass reading ``phi + b_c``, DVL
    ``(1 + s) v``, gyro ``w + b_w``; up to M nearest landmarks in the sonar's +-60 degrees, 30 m
    (known ids); a position fix every 10 s over the time ranges ``fixes``."""
    rng = np.random.default_rng(seed)
    n = F.default_noise()
    t = np.arange(1, STEPS + 1) * DT
    w = np.full(STEPS, turn)
    poses = [np.array([0.0, 0.0, phi0, speed, 0.0])]
    for k in range(STEPS):
        poses.append(np.asarray(models.motion(poses[-1], np.array([0.0, 0.0, w[k]]), DT)))
    poses = np.array(poses[1:])
    rand = rng.standard_normal
    compass = poses[:, 2] + compass_bias + float(n.r_heading) * rand(STEPS)
    dvl = (1 + dvl_scale) * poses[:, 3:5] + float(n.r_vel[0]) * rand((STEPS, 2))
    control = np.stack([np.zeros(STEPS), np.zeros(STEPS), w + gyro_bias], axis=1)
    idx = np.arange(0, STEPS, 20)
    side = rng.choice([-1, 1], idx.size) * rng.uniform(5, 15, idx.size)
    normal = np.stack([-np.sin(poses[idx, 2]), np.cos(poses[idx, 2])], axis=1)
    field = poses[idx, :2] + side[:, None] * normal + rng.uniform(-3, 3, (idx.size, 2))
    sonar = np.ones((STEPS, M, 2))
    ids = np.full((STEPS, M), -1)
    for k in range(STEPS):
        d = field - poses[k, :2]
        rng_k = np.hypot(d[:, 0], d[:, 1])
        bearing = (np.arctan2(d[:, 1], d[:, 0]) - poses[k, 2] + np.pi) % (2 * np.pi) - np.pi
        seen = np.flatnonzero((rng_k < 30) & (np.abs(bearing) < np.pi / 3))
        seen = seen[np.argsort(rng_k[seen])][:M]
        for j, i in enumerate(seen):
            sonar[k, j] = (
                rng_k[i] + float(n.r_range) * rand(),
                bearing[i] + float(n.r_bearing) * rand(),
            )
            ids[k, j] = i
    valid = (ids >= 0) & landmarks
    fix = poses[:, :2] + fix_std * rand((STEPS, 2))
    on = np.zeros(STEPS, bool)
    for a, b in fixes:
        on |= (t >= a) & (t < b) & (np.round(t / DT).astype(int) % 20 == 0)
    inputs = step_inputs(
        jnp.full(STEPS, DT),
        control,
        compass=compass,
        dvl=dvl,
        sonar=sonar,
        sonar_valid=valid,
        sonar_id=ids,
        fix=np.where(on[:, None], fix, np.nan),  # no value where there is no fix
        fix_std=np.full(STEPS, fix_std),
        fix_count=on.astype(int),
    )
    return inputs, poses


def _run(model, inputs, heading_std, params=None, options=KNOWN):
    params = _params() if params is None else params
    b0 = F.init_belief(
        [0.0, 0.0, 0.3, 1.5, 0.0],
        [0.1, 0.1, heading_std, 0.05, 0.05],
        N_MAX,
        model=model,
        noise=params.noise,
    )
    return F.run_filter(params, b0, inputs, options.replace(model=model))


# The missions below run with one model (one compiled program): gyro bias, compass bias, DVL
# scale (bias[:, 0], bias[:, 1], bias[:, 2]).
NAV3 = NavModel(compass_bias=True, dvl_scale=True, gyro_bias=True)
CONSTANT = dict(compass_bias_walk=0.0, dvl_scale_walk=0.0, gyro_bias_walk=0.0)


def test_constant_compass_bias_converges_within_three_sigma():
    """The initial heading known to 0.5 degrees, landmarks mapped from the start, a constant
    3-degree compass bias (prior 5 degrees): the bias state settles on the truth within 3 of
    its predicted sigmas, that sigma near (within 15 % of) the bound the initial heading
    allows, (1/sigma_b^2 + 1/sigma_phi0^2)^(-1/2), and never below it; the heading error
    stays within 3 initial sigmas, while the paper's filter, taking the compass at its word,
    ends with its heading off by the bias."""
    params = _params(**CONSTANT)
    inputs, poses = _simulate(1, compass_bias=3 * DEG)
    final, out = _run(NAV3, inputs, 0.5 * DEG, params)
    sigma = np.sqrt(np.asarray(out.bias_cov)[:, 1, 1])
    err = np.asarray(out.bias)[:, 1] - 3 * DEG
    assert np.all(np.abs(err[20:]) < 3 * sigma[20:])
    bound = (float(params.noise.compass_bias_std) ** -2 + (0.5 * DEG) ** -2) ** -0.5
    assert np.all(sigma >= bound * (1 - 1e-9)) and sigma[-1] < 1.15 * bound
    heading_err = np.asarray(out.pose)[:, 2] - poses[:, 2]
    assert np.max(np.abs(heading_err)) < 3 * 0.5 * DEG
    _, paper = _run(NavModel(), inputs, 0.5 * DEG, params)
    assert np.mean(np.asarray(paper.pose)[-50:, 2] - poses[-50:, 2]) > 2 * DEG
    assert (
        final.status == 0 and out.bias.shape == (STEPS, 3) and out.bias_cov.shape == (STEPS, 3, 3)
    )


def test_dvl_scale_on_a_straight_run_with_landmarks():
    """A straight run (no turn) with the DVL reading 3 % fast: the landmarks' ranges tell the
    true speed, so the scale state finds 0.03 within 3 sigma (sigma < 0.005) and the track has
    a third of the paper filter's along-track error; without landmarks nothing tells speed
    from scale, and the filter knows it: the DVL reads the velocity entries, so the scale is
    seen through the position only and its std stays at its prior (an EKF with the scale in
    the DVL's measurement equation gains information from the linearization point moving and
    drifts: 38 % of the distance on the St Pere log, docs/model.md)."""
    params = _params(**CONSTANT, dvl_scale_std=0.05)
    inputs, poses = _simulate(2, turn=0.0, dvl_scale=0.03)
    _, out = _run(NAV3, inputs, 0.5 * DEG, params)
    s, sigma = np.asarray(out.bias)[:, 2], np.sqrt(np.asarray(out.bias_cov)[:, 2, 2])
    assert abs(s[-1] - 0.03) < 3 * sigma[-1] and sigma[-1] < 0.005
    along = np.asarray(out.pose)[-1, 0] - poses[-1, 0]
    _, paper = _run(NavModel(), inputs, 0.5 * DEG, params)
    along_paper = np.asarray(paper.pose)[-1, 0] - poses[-1, 0]
    assert abs(along) < 0.3 * abs(along_paper)
    _, blind = _run(NAV3, F.no_sonar(inputs), 0.5 * DEG, params)
    blind_sigma = np.sqrt(np.asarray(blind.bias_cov)[:, 2, 2])
    np.testing.assert_allclose(blind_sigma, 0.05, rtol=1e-9)
    np.testing.assert_allclose(np.asarray(blind.bias)[:, 2], 0.0, atol=1e-12)


# ---------------------------------------------------------------------------------------------
# Observability of a compass bias


def test_compass_bias_observable_only_with_heading_knowledge():
    """The compass reads phi + b_c: rotating the heading by d and the bias by -d changes no
    reading of the compass, the DVL or the IMU, nor (the map rotating along) of the sonar. Only
    what fixes the heading in the world frame separates them: the initial heading's prior and
    position fixes. With a 10-degree initial heading std and a 5-degree bias prior, constant
    biases:

    - compass, DVL, IMU alone: the bias variance never drops below its prior minus what the
      initial heading allows, (1/sigma_b^2 + 1/sigma_phi0^2)^-1 (80 % of the prior), and ends
      there;
    - landmarks seen while the heading was unknown do not help either (with FEJ, whose
      Jacobians keep the rotation unobservable; the standard EKF's do not, and its variance
      drops below the bound: the known inconsistency of EKF-SLAM);
    - fixes (every 10 s, 0.5 m) make it observable: its std drops below 0.3 degrees, the
      estimate within 3 sigma of the truth.

    And a bias that drifts (random walk 5e-3 rad/sqrt(s)), fixes during the first 30 s only,
    the vehicle circling back over the landmarks it mapped then: the landmarks seen while the
    heading was known keep the bias observable after the fixes end (std at the end under half
    the std without landmarks, which random-walks away)."""
    params = _params(**CONSTANT)
    prior, phi0 = float(params.noise.compass_bias_std), 10 * DEG
    bound = 1.0 / (prior**-2 + phi0**-2)

    def bias_var(landmarks, fixes, params=params, options=KNOWN, turn=0.015):
        inputs, _ = _simulate(3, compass_bias=2 * DEG, landmarks=landmarks, fixes=fixes, turn=turn)
        final, out = _run(NAV3, inputs, phi0, params, options)
        assert final.status == 0
        return np.asarray(out.bias_cov)[:, 1, 1], np.asarray(out.bias)[:, 1]

    alone, _ = bias_var(False, ())
    assert np.all(alone >= bound * (1 - 1e-9)) and alone[-1] < 1.01 * bound
    mapped, _ = bias_var(True, (), options=KNOWN.replace(jacobians="fej"))
    assert np.all(mapped >= bound * (1 - 1e-3))
    fixed, est = bias_var(False, ((0, 1e9),))
    assert np.sqrt(fixed[-1]) < 0.3 * DEG and abs(est[-1] - 2 * DEG) < 3 * np.sqrt(fixed[-1])

    drifting = _params(**{**CONSTANT, "compass_bias_walk": 5e-3})
    early, est = bias_var(True, ((0, 30),), drifting, turn=0.08)
    lost, _ = bias_var(False, ((0, 30),), drifting, turn=0.08)
    assert np.sqrt(early[-1]) < 0.5 * np.sqrt(lost[-1]) and lost[-1] > lost[60]
    assert abs(est[-1] - 2 * DEG) < 3 * np.sqrt(early[-1])


# ---------------------------------------------------------------------------------------------
# Batching, the paper's model, the interface


def test_vmapped_batch_mixing_fixes_equals_each_mission_alone():
    params = _params()
    fixes = ((), ((0, 60),), ((30, 1e9),))
    runs = [_simulate(4, compass_bias=DEG, fixes=f)[0] for f in fixes]
    batch = jax.tree.map(lambda *a: jnp.stack(a), *runs)
    b0 = F.init_belief(
        [0.0, 0.0, 0.3, 1.5, 0.0],
        [0.1, 0.1, 0.05, 0.05, 0.05],
        N_MAX,
        model=NAV3,
        noise=params.noise,
    )
    options = KNOWN.replace(model=NAV3)
    fin_b, out_b = jax.vmap(lambda i: F.run_filter(params, b0, i, options))(batch)
    for k, inp in enumerate(runs):
        fin, out = F.run_filter(params, b0, inp, options)
        for a, b in zip(jax.tree.leaves((fin, out)), jax.tree.leaves((fin_b, out_b)), strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b)[k], rtol=1e-10, atol=1e-12)
        assert int(np.sum(out.dof_fix)) == 2 * int(np.sum(inp.fix_count))
    assert np.sum(out_b.dof_fix[0]) == 0 and np.all(np.sum(out_b.dof_fix[1:], axis=1) > 0)


def test_all_off_is_the_default_filter_and_fix_values_without_count_are_ignored():
    inputs, _ = _simulate(5)
    params = _params()
    fin, out = _run(NavModel(), inputs, 0.05)
    b0 = F.init_belief([0.0, 0.0, 0.3, 1.5, 0.0], [0.1, 0.1, 0.05, 0.05, 0.05], N_MAX)
    fin_d, out_d = F.run_filter(params, b0, inputs, FilterOptions(association="known"))
    clean = inputs._replace(fix=jnp.zeros_like(inputs.fix), fix_std=jnp.ones_like(inputs.fix_std))
    fin_c, out_c = F.run_filter(params, b0, clean, FilterOptions(association="known"))
    runs = [jax.tree.leaves(x) for x in ((fin, out), (fin_d, out_d), (fin_c, out_c))]
    for a, b, c in zip(*runs, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        np.testing.assert_array_equal(np.asarray(a), np.asarray(c))
    assert out.bias.shape == (STEPS, 0) and out.bias_cov.shape == (STEPS, 0, 0)
    assert np.all(out.dof_fix == 0) and np.all(out.nis_fix == 0) and fin.nav_dim == 5


def test_fixes_enter_the_loglik_and_gradients_reach_the_bias_noise():
    """A fix's log-likelihood is part of its step's; the gradient of the total with respect to
    a random-walk density and an initial std matches central differences."""
    inputs, _ = _simulate(6, compass_bias=DEG, fixes=((0, 1e9),))
    params = _params()
    nav_only = F.no_sonar(inputs)  # so a step's outputs are the prior of the next one's fix
    _, out = _run(NAV3, nav_only, 2 * DEG, params)
    blind = nav_only._replace(fix_count=jnp.zeros_like(inputs.fix_count))
    _, no_fix = _run(NAV3, blind, 2 * DEG, params)
    # the first fix: the same prior in both runs, the no-fix run's posterior of that step
    k = int(np.flatnonzero(np.asarray(inputs.fix_count))[0])
    assert int(out.dof_fix[k]) == 2 and np.all(np.asarray(out.dof_fix)[:k] == 0)
    s_fix = np.asarray(no_fix.pose_cov[k, :2, :2]) + np.eye(2) * 0.5**2  # P_xy(k|k-1) + R
    nu = np.asarray(inputs.fix[k]) - np.asarray(no_fix.pose[k, :2])
    d2 = nu @ np.linalg.solve(s_fix, nu)
    ll = -0.5 * (d2 + np.log(np.linalg.det(2 * np.pi * s_fix)))
    np.testing.assert_allclose(float(out.nis_fix[k]), d2, rtol=1e-9)
    np.testing.assert_allclose(float(out.loglik[k] - no_fix.loglik[k]), ll, rtol=1e-9)

    def total(walk, std):
        noise = params.noise._replace(compass_bias_walk=walk, dvl_scale_std=std)
        _, o = _run(NAV3, inputs, 2 * DEG, params._replace(noise=noise))
        return jnp.sum(o.loglik)

    walk, std = jnp.asarray(1e-3), jnp.asarray(0.02)
    g = jax.grad(total, argnums=(0, 1))(walk, std)
    h = 1e-6
    fd = [
        (total(walk + h, std) - total(walk - h, std)) / (2 * h),
        (total(walk, std + h) - total(walk, std - h)) / (2 * h),
    ]
    np.testing.assert_allclose(np.asarray(g), np.asarray(fd), rtol=1e-5)
    assert np.all(np.asarray(g) != 0)


def test_belief_and_model_must_agree():
    inputs, _ = _simulate(0)
    b0 = F.init_belief([0.0, 0.0, 0.3], [0.1, 0.1, 0.05], N_MAX)
    with pytest.raises(ValueError, match="init_belief"):
        F.run_filter(_params(), b0, inputs, KNOWN.replace(model=COMPASS))
    with pytest.raises(TypeError, match="NavModel"):
        F.init_belief([0.0, 0.0, 0.3], [0.1, 0.1, 0.05], N_MAX, model="compass")


def test_float32_with_every_bias_state():
    inputs, poses = _simulate(7, compass_bias=2 * DEG, dvl_scale=0.01, fixes=((0, 60),))
    params = F.default_params(jnp.float32)
    b0 = F.init_belief(
        jnp.asarray([0.0, 0.0, 0.3, 1.5, 0.0], jnp.float32),
        [0.1, 0.1, 0.05, 0.05, 0.05],
        N_MAX,
        model=ALL,
        noise=params.noise,
    )
    fin, out = F.run_filter(params, b0, inputs, KNOWN.replace(model=ALL))
    assert out.bias.dtype == jnp.float32 and out.bias.shape == (STEPS, 4)
    assert int(fin.status) == 0 and np.all(np.isfinite(np.asarray(out.bias_cov)))
    assert np.max(np.hypot(*(np.asarray(out.pose)[:, :2] - poses[:, :2]).T)) < 5.0
