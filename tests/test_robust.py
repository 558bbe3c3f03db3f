"""The Student-t (heavy-tailed) sonar model: the update against the independent numpy
reference (tests/reference_robust.py), its Gaussian limit, the gates' quantiles, and positive
definiteness over a long run."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from jaxslam import association, ekf, models
from jaxslam.contracts import FilterOptions
from tests import reference_ekf as ref_ekf
from tests import reference_robust as ref

N_MAX = 4


def _belief(rng):
    """A belief with 3 active landmarks of 4 slots and a random positive definite P."""
    n = 5 + 2 * N_MAX
    b = ekf.init_belief(jnp.zeros(5), jnp.full(5, 0.1), N_MAX, dtype=jnp.float64)
    lms = np.array([[4.0, 1.0], [3.0, -2.0], [6.0, 0.5]])
    mean = np.zeros(n)
    mean[:5] = [0.3, -0.2, 0.1, 1.0, 0.1]
    mean[5:11] = lms.reshape(-1)
    a = rng.normal(size=(11, 11)) * 0.05
    cov = np.zeros((n, n))
    cov[:11, :11] = a @ a.T + 0.01 * np.eye(11)
    active = np.array([True, True, True, False])
    return b._replace(mean=jnp.asarray(mean), cov=jnp.asarray(cov), active=jnp.asarray(active))


def _returns(belief, outlier):
    """Returns of landmarks 0, 1, 2 near their predictions; the second one ``outlier`` off."""
    pose = np.asarray(belief.mean[:3])
    lms = np.asarray(belief.mean[5:]).reshape(N_MAX, 2)
    z = []
    for j, off in ((0, (0.05, 0.01)), (1, (0.2 + outlier, -0.03 - outlier / 10)), (2, (-0.1, 0.0))):
        h, _, _ = ref_ekf.range_bearing(pose, lms[j])
        z.append(h + np.array(off))
    return np.array(z)


def _reference(belief, z, noise, dof, iterations):
    pose = np.asarray(belief.mean[:3])
    n = belief.mean.shape[0]
    lms = np.asarray(belief.mean[5:]).reshape(N_MAX, 2)
    hs, nus = [], []
    for j in range(3):
        h, hp, hm = ref_ekf.range_bearing(pose, lms[j])
        full = np.zeros((2, n))
        full[:, :3] = hp
        full[:, 5 + 2 * j : 7 + 2 * j] = hm
        hs.append(full)
        nus.append(np.array([z[j, 0] - h[0], ref_ekf.wrap_angle(z[j, 1] - h[1])]))
    return ref.student_t_update(
        np.asarray(belief.mean),
        np.asarray(belief.cov),
        hs,
        nus,
        float(noise.r_range),
        float(noise.r_bearing),
        dof,
        iterations,
    )


def _update(belief, z, noise, sonar_model, iterations):
    gating = association.gate(
        belief.mean, belief.cov, belief.active, jnp.asarray(z), noise.r_range, noise.r_bearing
    )
    slot = jnp.array([0, 1, 2], jnp.int32)
    fuse = jnp.ones(3, bool)
    return ekf.update_sonar(
        noise, belief, gating, slot, fuse, jnp.asarray(z), sonar_model, iterations
    )


@pytest.mark.parametrize("dof", [1.5, 4.0, 30.0])
@pytest.mark.parametrize("outlier", [0.0, 2.0])
def test_student_t_update_matches_the_numpy_reference(dof, outlier):
    rng = np.random.default_rng(3)
    belief = _belief(rng)
    noise = ekf.default_noise(jnp.float64)._replace(
        r_range=jnp.asarray(0.1), r_bearing=jnp.asarray(0.02), sonar_dof=jnp.asarray(dof)
    )
    z = _returns(belief, outlier)
    new, nis, rows, loglik = _update(belief, z, noise, "student_t", 3)
    want = _reference(belief, z, noise, dof, 3)
    assert int(rows) == 6
    np.testing.assert_allclose(np.asarray(new.mean), want["x"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(new.cov), want["P"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(float(nis), want["nis"], rtol=1e-12)
    np.testing.assert_allclose(float(loglik), want["loglik"], rtol=1e-12)
    # the outlier is the return the model trusts least
    if outlier:
        assert np.argmin(want["weights"]) == 1 and want["weights"][1] < 0.5


def test_student_t_update_is_the_gaussian_one_when_dof_is_infinite():
    rng = np.random.default_rng(4)
    belief = _belief(rng)
    noise = ekf.default_noise(jnp.float64)._replace(
        r_range=jnp.asarray(0.1), r_bearing=jnp.asarray(0.02)
    )
    z = _returns(belief, 1.0)
    gauss = _update(belief, z, noise, "gaussian", 3)
    t_inf = _update(belief, z, noise._replace(sonar_dof=jnp.asarray(jnp.inf)), "student_t", 3)
    t_big = _update(belief, z, noise._replace(sonar_dof=jnp.asarray(1e10)), "student_t", 3)
    for got in (t_inf, t_big):
        np.testing.assert_allclose(got[0].mean, gauss[0].mean, rtol=0, atol=1e-9)
        np.testing.assert_allclose(got[0].cov, gauss[0].cov, rtol=0, atol=1e-9)
        np.testing.assert_allclose(got[1], gauss[1], rtol=1e-9)
    np.testing.assert_allclose(t_inf[3], gauss[3], rtol=1e-12)  # the log-likelihood too
    # zero iterations: the weights stay 1, the Gaussian update with the t's likelihood
    t0 = _update(belief, z, noise, "student_t", 0)
    np.testing.assert_allclose(t0[0].cov, gauss[0].cov, rtol=0, atol=1e-12)


def test_the_student_t_loglik_is_scipys():
    rng = np.random.default_rng(5)
    a = rng.normal(size=(4, 4))
    s = a @ a.T + np.eye(4)
    nu = rng.normal(size=4) * 3
    nis = nu @ np.linalg.solve(s, nu)
    logdet = np.linalg.slogdet(s)[1]
    got = ekf.student_t_loglik(jnp.asarray(nis), jnp.asarray(logdet), 4, jnp.asarray(3.0))
    np.testing.assert_allclose(float(got), stats.multivariate_t(np.zeros(4), s, df=3).logpdf(nu))


@pytest.mark.parametrize("dof", [1.0, 4.0, 25.0, np.inf])
@pytest.mark.parametrize("prob", [0.9, 0.99, 0.9999])
def test_gate_quantiles_are_the_student_t_ones(dof, prob):
    got = association.gate_quantile(jnp.asarray(prob), jnp.asarray(dof))
    np.testing.assert_allclose(float(got), ref.t_gate_quantile(prob, dof, 2), rtol=1e-9)
    joint = association.t_even_quantiles(jnp.asarray(prob), jnp.asarray(dof), 4)
    want = [0.0] + [ref.t_gate_quantile(prob, dof, 2 * k) for k in range(1, 5)]
    np.testing.assert_allclose(np.asarray(joint), want, rtol=1e-7)


def test_gate_quantile_gradient_is_finite_at_infinite_dof():
    g = jax.grad(lambda p, d: association.gate_quantile(p, d), argnums=(0, 1))
    gp, gd = g(jnp.asarray(0.99), jnp.asarray(jnp.inf))
    assert np.isfinite(float(gp)) and float(gd) == 0.0
    # d/ddof by central differences at a finite dof
    d, h = 4.0, 1e-5
    fd = (association.gate_quantile(0.99, d + h) - association.gate_quantile(0.99, d - h)) / (2 * h)
    np.testing.assert_allclose(float(g(jnp.asarray(0.99), jnp.asarray(d))[1]), float(fd), 1e-6)


def test_a_student_t_run_keeps_p_positive_definite_over_a_million_steps():
    """10^6 steps of a small map (2 landmarks re-observed every step, every 50th return an
    outlier 20 scale units off): P stays symmetric and positive definite, its log-determinant
    finite, and no update fails."""
    steps = 1_000_000
    lms = jnp.array([[5.0, 2.0], [4.0, -3.0]])
    noise = ekf.default_noise(jnp.float64)._replace(
        r_range=jnp.asarray(0.1), r_bearing=jnp.asarray(0.01), sonar_dof=jnp.asarray(3.0)
    )
    params = ekf.default_params(jnp.float64)._replace(noise=noise, tentative_window=0.0)
    options = FilterOptions(association="known", sonar_model="student_t")
    b0 = ekf.init_belief(jnp.zeros(5), jnp.full(5, 0.1), 2, dtype=jnp.float64)

    def step(belief, k):
        pose = jnp.zeros(3)  # the vehicle holds station: the returns are fixed up to noise
        key = jax.random.fold_in(jax.random.PRNGKey(0), k)
        e = jax.random.normal(key, (2, 2)) * jnp.array([[0.1, 0.01]])
        e = e + jnp.where(k % 50 == 0, jnp.array([[2.0, 0.2]]), 0.0)
        z = jax.vmap(models.sonar, (None, 0))(pose, lms) + e
        inputs = ekf.StepInputs(
            dt=jnp.asarray(0.1),
            control=jnp.zeros(3),
            compass=jnp.asarray(0.0),
            compass_count=jnp.asarray(1, jnp.int32),
            dvl=jnp.zeros(2),
            dvl_count=jnp.asarray(1, jnp.int32),
            sonar=z,
            sonar_valid=jnp.ones(2, bool),
            sonar_id=jnp.arange(2, dtype=jnp.int32),
            sonar_overflow=jnp.asarray(0, jnp.int32),
            fix=jnp.zeros(2),
            fix_std=jnp.asarray(1.0),
            fix_count=jnp.asarray(0, jnp.int32),
        )
        belief, _ = ekf.step(params, belief, inputs, options)
        chol = jnp.linalg.cholesky(belief.cov)
        return belief, jnp.all(jnp.isfinite(chol))

    final, pd = jax.jit(lambda b: jax.lax.scan(step, b, jnp.arange(steps)))(b0)
    assert bool(jnp.all(pd))
    np.testing.assert_allclose(final.cov, final.cov.T, rtol=0, atol=1e-15)
    assert float(jnp.min(jnp.linalg.eigvalsh(final.cov))) > 0
    assert int(final.counts.failed_updates) == 0 and int(final.status) == 0
    assert int(final.counts.fused) > 1.9 * steps
