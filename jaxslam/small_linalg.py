"""Cholesky factorisation and triangular solves of the small systems of the filter and the
association (S of an update: R = 2 to 16 rows), written out entry by entry.

For a static ``R <= UNROLLED_ROWS`` the loops are unrolled at trace time and XLA fuses them
into a few small loops; XLA's own cholesky and triangular-solve expansions cost 10-25 us each
on a CPU whatever the size (measured at R = 8, n = 133: the joint sonar update took 127 us, of
which the factorisation and its three solves took about 90; 32 us with these). Above
``UNROLLED_ROWS`` they call ``jnp.linalg.cholesky`` and ``jax.scipy.linalg`` (the unrolled
graph grows as R**2 and would slow the compile). Pure functions of single arrays.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

UNROLLED_ROWS = 16  # up to this many rows the loops are unrolled


def cholesky(s: Float[Array, "R R"]) -> Float[Array, "R R"]:
    """The lower Cholesky factor of ``s``, NaN where ``s`` is not positive definite (as
    ``jnp.linalg.cholesky``); unrolled for ``R <= UNROLLED_ROWS``. A failed pivot gives NaN
    in the value but a zero, not NaN, derivative."""
    r = s.shape[0]
    if r > UNROLLED_ROWS:
        return jnp.linalg.cholesky(s)
    low = [[None] * r for _ in range(r)]
    for j in range(r):
        d = s[j, j] - sum((low[j][k] * low[j][k] for k in range(j)), jnp.zeros((), s.dtype))
        good = d > 0
        ljj = jnp.where(good, jnp.sqrt(jnp.where(good, d, 1.0)), jnp.nan)
        low[j][j] = ljj
        inv = 1.0 / jnp.where(good, ljj, 1.0)
        for i in range(j + 1, r):
            dot = sum((low[i][k] * low[j][k] for k in range(j)), jnp.zeros((), s.dtype))
            low[i][j] = jnp.where(good, (s[i, j] - dot) * inv, jnp.nan)
    zero = jnp.zeros((), s.dtype)
    return jnp.stack(
        [jnp.stack([low[i][j] if j <= i else zero for j in range(r)]) for i in range(r)]
    )


def forward_substitution(chol: Float[Array, "R R"], b: Float[Array, "R k"]) -> Float[Array, "R k"]:
    """``L^-1 b`` for the lower-triangular ``L = chol`` (row by row; unrolled for
    ``R <= UNROLLED_ROWS``)."""
    r = chol.shape[0]
    if r > UNROLLED_ROWS:
        return jax.scipy.linalg.solve_triangular(chol, b, lower=True)
    rows = []
    for i in range(r):
        acc = b[i]
        for k in range(i):
            acc = acc - chol[i, k] * rows[k]
        rows.append(acc / chol[i, i])
    return jnp.stack(rows)


def cho_solve(chol: Float[Array, "R R"], b: Float[Array, "R k"]) -> Float[Array, "R k"]:
    """``S^-1 b`` from the lower Cholesky factor of ``S``: a forward and a back substitution
    (``jax.scipy.linalg.cho_solve`` above ``UNROLLED_ROWS`` rows)."""
    r = chol.shape[0]
    if r > UNROLLED_ROWS:
        return jax.scipy.linalg.cho_solve((chol, True), b)
    y = forward_substitution(chol, b)
    rows = [None] * r
    for i in reversed(range(r)):
        acc = y[i]
        for k in range(i + 1, r):
            acc = acc - chol[k, i] * rows[k]
        rows[i] = acc / chol[i, i]
    return jnp.stack(rows)
