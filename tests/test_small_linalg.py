"""The unrolled Cholesky factorisation and triangular solves (jaxslam.small_linalg) against
numpy float64, on both sides of the unrolling bound, with failures and derivatives."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxslam import small_linalg as sl


def spd(r, seed):
    rng = np.random.default_rng(seed)
    a = rng.standard_normal((r, r))
    return a @ a.T + 0.1 * np.eye(r), rng.standard_normal((r, 7))


@pytest.mark.parametrize("r", [1, 2, 3, 5, 8, sl.UNROLLED_ROWS, sl.UNROLLED_ROWS + 1])
def test_factor_and_solves_match_numpy(r):
    s, b = spd(r, r)
    chol = np.asarray(sl.cholesky(jnp.asarray(s)))
    np.testing.assert_allclose(chol, np.linalg.cholesky(s), rtol=1e-10, atol=1e-12)
    assert np.all(np.triu(chol, 1) == 0)
    y = np.asarray(sl.forward_substitution(jnp.asarray(chol), jnp.asarray(b)))
    np.testing.assert_allclose(y, np.linalg.solve(np.linalg.cholesky(s), b), rtol=1e-9)
    x = np.asarray(sl.cho_solve(jnp.asarray(chol), jnp.asarray(b)))
    np.testing.assert_allclose(x, np.linalg.solve(s, b), rtol=1e-8, atol=1e-10)


@pytest.mark.parametrize("r", [3, 8])
def test_not_positive_definite_gives_nan_and_a_finite_derivative(r):
    s, _ = spd(r, 0)
    s[r - 1, r - 1] = -1.0  # the last pivot fails
    chol = np.asarray(sl.cholesky(jnp.asarray(s)))
    np.testing.assert_allclose(chol[: r - 1, : r - 1], np.linalg.cholesky(s[: r - 1, : r - 1]))
    assert np.isnan(chol[r - 1, r - 1])

    def loss(m):
        c = sl.cholesky(m)
        return jnp.sum(jnp.where(jnp.isfinite(c), c, 0.0))

    assert np.all(np.isfinite(np.asarray(jax.grad(loss)(jnp.asarray(s)))))


def test_derivative_of_the_solve_matches_finite_differences():
    s, b = spd(6, 3)

    def f(scale):
        m = jnp.asarray(s) * scale + jnp.eye(6)
        return jnp.sum(sl.cho_solve(sl.cholesky(m), jnp.asarray(b)) ** 2)

    h = 1e-6
    fd = (float(f(1.0 + h)) - float(f(1.0 - h))) / (2 * h)
    np.testing.assert_allclose(float(jax.grad(f)(1.0)), fd, rtol=1e-6)
